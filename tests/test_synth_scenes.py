"""Procedural rooms: the variety the issue asks for, exact plane geometry, and material families."""

import collections

import numpy as np
import pytest

from seqplanes.synth.materials import FAMILIES, albedo_map, build_texture, sample_material, sample_texture
from seqplanes.synth.scenes import make_room

SEEDS = range(60)


@pytest.fixture(scope="module")
def rooms():
    return [make_room(s) for s in SEEDS]


def test_room_variety(rooms):
    walls = collections.Counter(r.info["walls"] for r in rooms)
    assert set(walls) <= set(range(4, 9)) and len(walls) >= 4
    assert sum(not r.manhattan for r in rooms) >= 0.2 * len(rooms)
    assert all(2 <= r.info["furniture"] <= 10 for r in rooms)
    assert all(1 <= r.info["curved"] <= 4 for r in rooms)
    assert any(r.info["slope"] for r in rooms) and any(r.info["step"] for r in rooms)
    assert all(1 <= len(r.lights) <= 3 for r in rooms)
    kinds = collections.Counter(s.kind for r in rooms for s in r.surfaces)
    for k in ("wall", "floor", "ceiling", "door", "picture", "window", "table", "cabinet", "shelf", "bed",
              "sphere", "cylinder", "blob"):
        assert kinds[k] > 0, k
    # every room has its walls, one floor and one ceiling, and at least one door
    for r in rooms:
        k = collections.Counter(s.kind for s in r.surfaces)
        assert k["wall"] == r.info["walls"] and k["floor"] == 1 and k["ceiling"] == 1 and k["door"] >= 1


def test_plane_ids_and_geometry_are_exact(rooms):
    for r in rooms:
        ids = [s.plane_id for s in r.surfaces if s.is_plane]
        assert ids == list(range(1, len(ids) + 1))
        assert [p["id"] for p in r.plane_table()] == ids
        for s in r.surfaces:
            if s.is_plane:
                assert abs(np.linalg.norm(s.normal) - 1) < 1e-12
                assert np.abs(s.vertices @ s.normal - s.offset).max() < 1e-9
                assert abs(s.axis_u @ s.normal) < 1e-9 and abs(s.axis_v @ s.normal) < 1e-9
            else:
                assert s.vertex_normals.shape == s.vertices.shape


def test_wall_items_stand_1_to_5_cm_proud(rooms):
    n = 0
    for r in rooms:
        walls = [s for s in r.surfaces if s.kind == "wall"]
        for s in r.surfaces:
            if s.kind not in ("door", "picture", "board", "window"):
                continue
            gaps = [w.offset - s.offset for w in walls if w.normal @ s.normal > 1 - 1e-9
                    and 0 < w.offset - s.offset < 0.1]
            assert gaps and 0.01 - 1e-9 <= min(gaps) <= 0.05 + 1e-9, (s.kind, gaps)
            n += 1
    assert n > 100


def test_free_space_keeps_cameras_out_of_furniture(rooms):
    rng = np.random.default_rng(0)
    for r in rooms[:20]:
        lo, hi = r.floor_polygon.min(0), r.floor_polygon.max(0)
        X = np.c_[rng.uniform(lo, hi, (4000, 2)), rng.uniform(1.0, 2.0, 4000)]
        free = r.free(X)
        assert free.any()
        for ob in r.obstacles:
            inside = np.all([((X[:, :2] - a) @ np.array([e[1], -e[0]])) <= 0
                             for a, e in zip(ob.polygon, np.roll(ob.polygon, -1, 0) - ob.polygon)], axis=0)
            assert not (free & inside & (ob.top > X[:, 2])).any()


def test_same_seed_same_room():
    a, b = make_room(123), make_room(123)
    assert len(a.surfaces) == len(b.surfaces)
    for s, t in zip(a.surfaces, b.surfaces):
        assert s.kind == t.kind and np.array_equal(s.vertices, t.vertices) and s.material.seed == t.material.seed


def test_material_families_cover_the_issue(rooms):
    fams = collections.Counter(s.material.family for r in rooms for s in r.surfaces)
    assert len(FAMILIES) >= 6 and set(fams) == set(FAMILIES)
    rng = np.random.default_rng(3)
    flat = 0
    for _ in range(40):
        m = sample_material(rng, "wall")
        img = albedo_map(m, 0.0, 0.0, 64, 64, 0.02)
        assert img.dtype == np.float32 and img.shape == (64, 64, 3) and 0 <= img.min() and img.max() <= 1
        flat += float(img.std() / img.mean()) < 0.05
    assert flat >= 10, "real rooms have many near-textureless walls"


@pytest.mark.parametrize("kind", ["wall", "floor", "furniture", "picture", "fabric"])
def test_texture_is_anchored_to_plane_coordinates(kind):
    """Two grids over overlapping parts of a surface give the same texels where they overlap."""
    rng = np.random.default_rng(hash(kind) % 1000)
    for _ in range(6):
        m = sample_material(rng, kind)
        t = 0.01
        A = albedo_map(m, 0.37, -0.21, 80, 50, t)
        B = albedo_map(m, 0.37 + 20 * t, -0.21 + 10 * t, 80, 50, t)
        np.testing.assert_allclose(A[10:, 20:], B[:40, :60], atol=1e-5)


def test_texture_lookup_and_mips():
    m = sample_material(np.random.default_rng(1), "floor")
    tex = build_texture(m, (0.0, 1.0), (0.0, 0.5), 0.01)
    assert len(tex.levels) >= 4
    # at texel centres level 0 returns the texels themselves
    j, i = 7, 13
    u = np.array([tex.u0 + (i + 0.5) * tex.texel])
    v = np.array([tex.v0 + (j + 0.5) * tex.texel])
    np.testing.assert_allclose(sample_texture(tex, u, v), tex.levels[0][j:j + 1, i], atol=1e-6)
    # a footprint of 8 texels reads level 3, the 8x8 box average, at that level's texel centres
    i3, j3 = 3, 2
    u3 = np.array([tex.u0 + (i3 + 0.5) * 8 * tex.texel])
    v3 = np.array([tex.v0 + (j3 + 0.5) * 8 * tex.texel])
    far = sample_texture(tex, u3, v3, footprint=np.array([tex.texel * 8]))
    np.testing.assert_allclose(far[0], tex.levels[0][8 * j3:8 * j3 + 8, 8 * i3:8 * i3 + 8].mean((0, 1)), atol=1e-5)
