"""Synthetic output pinned bit for bit: the rooms of a few seeds and two rendered 64x48 frames hash to the values
main's code gave before ``scenes.make_room`` was split into named steps (same seed, same room, same pixels).

The hashes hold per platform (numpy's and open3d's float results): a change of numpy or CPU that moves a last bit
shows here first; then check the output with the other synth tests and the commit before the change on the new
platform, and add that platform's hash beside the others. A code change moves every platform's hash, so it still
fails here.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from seqplanes.io.sequence_folder import depth_to_png
from seqplanes.synth.scenes import make_room
from seqplanes.synth.writer import render_sequence

# seed 25: non-Manhattan, sloped ceiling and step; 21: Manhattan with a step; 3: neither. One hash per platform where
# they differ: AVX-512 machines (Intel Xeon with AMX, sessions 1-6; the AMD EPYC of sessions 7-9), and an AVX2-only
# AMD EPYC (Zen 3, session 11: the same hashes at commit 67fe666 as after it, every other synth test passing), an
# AVX-512 AMD EPYC (Zen 5, family 26, numpy 2.4.6, session 17: the same hashes at commit 779ce6f as at a978ce8)
ROOM_SHA256 = {
    3: {"e9e4a86b0547271b8fc4a711f8c31039905a7b35ebdb76da7a67cba8ca831f5f",
        "ad81ce16dfb8d5330d4c62e6da949af9c2e47321594dd49f62c0d26c828e0093",
        "dbf63fbd8c7f050216e9bcc2dc74ace935c73caeb8c41a50a6c8f2ba8eb2d773"},
    21: {"2ce50e9f9d9fc00789984496e245c4c2907d5f01a454ebbb0648b09fc21d4d2d",
         "16c24e6f68fb61290a15c068d5be1e6ed34bf348bfc2e79965d47d5e232ed0ab",
         "80b0e5b1f1ccd9c729b0b7e698017d4d61e6e4aea5cdfaf81e2f79064046028b"},
    25: {"a94c3c79e391d79cdaa2f46cdd946e4dba77501c701692d65f3620e73fe2e0a7",
         "2678aed7dfa225e810d15e72f59309eeb813278b4539af73c63601030aaf5cc7",
         "d671d3286be5eabf2ffee0cc3bce18fabf28fd6c43deb3e87118fab51ac25d70"},
}
# render_sequence(seed, 0, 2 frames, "video", 64x48, procedural): rgb, depth (mm), plane ids, poses; one hash per
# platform where they differ (Intel Xeon with AMX, sessions 1-6; AMD EPYC, session 7: a boundary pixel of seed 0
# moves, the same at commit 6968f62 as after it)
FRAMES_SHA256 = {
    0: {"44cbc79c516b183d5d381efb957a50b44de5d42249a7adde98f8162f736091b2",
        "2602fe7203536c31bdcc3db2dd5555ed491cfb14ef8ee3832dd16ded9bc0dc10"},
    1: {"492858842ac830df35f4748157feacafeb00c6d1469baf2ea526a2ff10921e57"},
}


def _feed(h, *values) -> None:
    for v in values:
        if isinstance(v, np.ndarray):
            h.update(str(v.dtype).encode())
            h.update(str(v.shape).encode())
            h.update(np.ascontiguousarray(v).tobytes())
        elif v is None:
            h.update(b"None")
        else:
            h.update(repr(v).encode())


def room_digest(room) -> str:
    """SHA-256 of everything a room holds: plan, lights, every surface (geometry, material) and obstacle."""
    h = hashlib.sha256()
    _feed(h, room.seed, room.floor_polygon, room.height, room.lights, room.light_rgb, room.ambient, room.manhattan,
          repr(room.slope), sorted(room.info.items()))
    for s in room.surfaces:
        m = s.material
        _feed(h, s.plane_id, s.kind, s.obj, s.vertices, s.triangles, s.normal, s.offset, s.origin, s.axis_u, s.axis_v,
              s.vertex_normals, s.radius, s.emission, m.family, m.colors, m.scale, m.strength, m.seed)
    for o in room.obstacles:
        _feed(h, o.polygon, o.top)
    return h.hexdigest()


def frames_digest(seq) -> str:
    h = hashlib.sha256()
    for f in seq.frames:
        _feed(h, f.image, depth_to_png(f.depth), f.plane_ids, np.round(f.world_from_cam, 9))
    return h.hexdigest()


@pytest.mark.parametrize("seed", sorted(ROOM_SHA256))
def test_room_of_a_seed_is_pinned(seed):
    assert room_digest(make_room(seed)) in ROOM_SHA256[seed]


def test_pinned_rooms_cover_slope_step_and_non_manhattan():
    rooms = {s: make_room(s) for s in ROOM_SHA256}
    assert rooms[25].info["slope"] and rooms[25].info["step"] and not rooms[25].manhattan
    assert rooms[21].info["step"] and rooms[21].manhattan
    assert not rooms[3].info["slope"] and not rooms[3].info["step"]


@pytest.mark.parametrize("seed", sorted(FRAMES_SHA256))
def test_rendered_frames_of_a_seed_are_pinned(seed):
    seq = render_sequence(seed, 0, 2, "video", (64, 48), style="procedural")
    assert frames_digest(seq) in FRAMES_SHA256[seed]


def test_digest_sees_a_changed_room():
    room = make_room(3)
    room.surfaces[0].vertices[0, 0] += 1e-12  # one last bit of one wall corner
    assert room_digest(room) != ROOM_SHA256[3]
