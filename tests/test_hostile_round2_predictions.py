"""Hostile input, round 2 (issue 28), helper A's part: saved predictions (``seqplanes fuse``), the track-plane fit's
loop, scene.json (always strict JSON, read in linear time). The table reuses tests/test_hostile.py's ``Case``, its
``inputs`` fixture and its runner (exit code, the words of the one-line message, no traceback, nothing written);
each case failed on the code before issue 28 (a hang, exit 1, exit 0, or other words).
"""

from __future__ import annotations

import io
import json
import signal
import struct
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import test_hostile as th

from seqplanes.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
inputs = th.inputs  # the module fixture: a sequence, weights, its scene.json and saved predictions


# ------------------------------------------------------------------------------------------------
# builders of hostile predictions files (from the saved predictions of the oracle reconstruction)
# ------------------------------------------------------------------------------------------------


def _set(index, value):
    """An edit of one array: a copy with ``array[index] = value``."""
    def edit(a):
        a = a.copy()
        a[index] = value
        return a
    return edit


def _edited(**changes):
    return lambda i, t: th._predictions_edited(i, t, **changes)


def _meta_edited(edit):
    """The saved predictions with their metadata object changed by ``edit``."""
    def build(i, t):
        with np.load(i.predictions) as z:
            meta = json.loads(str(z["meta"][()]))
        edit(meta)
        return th._predictions_edited(i, t, meta=np.array(json.dumps(meta)))
    return build


def _deep_meta(i, t):
    """Metadata nested 200 000 levels deep (json.loads recursed until RecursionError: exit 1)."""
    with np.load(i.predictions) as z:
        text = str(z["meta"][()])
    deep = "[" * 200_000 + "]" * 200_000
    return th._predictions_edited(i, t, meta=np.array(text[:-1] + f', "deep": {deep}}}'))


def _members(path: Path) -> list[tuple[str, bytes]]:
    with zipfile.ZipFile(path) as zf:
        return [(info.filename, zf.read(info)) for info in zf.infolist()]


def _zip(path: Path, members, method=zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", method) as zf:
        for name, data in members:
            zf.writestr(name, data)
    return path


def _member_data_offset(raw: bytes, info: zipfile.ZipInfo) -> int:
    """Where ``info``'s data starts in ``raw`` (after its local header, whose name and extra lengths may differ
    from the central directory's)."""
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26: info.header_offset + 30])
    return info.header_offset + 30 + name_len + extra_len


def _renamed_member(i, t):
    """K.npy stored as ``K`` (no .npy): numpy returned its raw bytes, which fusion then indexed (exit 1)."""
    return _zip(t / "renamed.npz", [("K" if n == "K.npy" else n, d) for n, d in _members(i.predictions)])


def _bad_crc_on_meta(i, t):
    """The members stored uncompressed, one bit of the metadata flipped: only the CRC tells."""
    path = _zip(t / "crc.npz", _members(i.predictions), zipfile.ZIP_STORED)
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        raw[_member_data_offset(raw, zf.getinfo("meta.npy")) + 200] ^= 0x01
    path.write_bytes(bytes(raw))
    return path


def _corrupt_deflate(i, t):
    """Five bytes in the middle of summary_normals' compressed stream inverted."""
    raw = bytearray(i.predictions.read_bytes())
    with zipfile.ZipFile(i.predictions) as zf:
        info = zf.getinfo("summary_normals.npy")
    start = _member_data_offset(raw, info) + info.compress_size // 2
    raw[start: start + 5] = bytes(b ^ 0xFF for b in raw[start: start + 5])
    (t / "corrupt.npz").write_bytes(bytes(raw))
    return t / "corrupt.npz"


def _declared_size(path: Path, member: str, size: int) -> Path:
    """``path`` with ``member``'s unpacked size in the central directory set to ``size`` (a bomb's directory,
    without the bomb's data)."""
    raw = bytearray(path.read_bytes())
    end = raw.rindex(b"PK\x05\x06")
    entry = struct.unpack("<I", raw[end + 16: end + 20])[0]  # the central directory's first entry
    while True:
        assert raw[entry: entry + 4] == b"PK\x01\x02"
        name_len, extra_len, comment_len = struct.unpack("<HHH", raw[entry + 28: entry + 34])
        if raw[entry + 46: entry + 46 + name_len] == member.encode():
            raw[entry + 24: entry + 28] = struct.pack("<I", size)
            path.write_bytes(bytes(raw))
            return path
        entry += 46 + name_len + extra_len + comment_len


def _claims_2_3_gb(i, t):
    return _declared_size(th._predictions_edited(i, t), "planes_depth.npy", 2_300_000_000)


def _npy_header_claims(i, t):
    """summary_offsets.npy whose header claims 10^11 float64 (800 GB) over 64 bytes of data."""
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False, "shape": (10**11,)})
    members = [(n, head.getvalue() + bytes(64) if n == "summary_offsets.npy" else d)
               for n, d in _members(i.predictions)]
    return _zip(t / "header.npz", members)


def _scene_text(edit_text):
    def build(i, t, o):
        path = t / "scene.json"
        path.write_text(edit_text(i.scene.read_text()))
        return ["export-colmap", str(path), str(o / "model")]
    return build


def _huge_width_digits(text: str) -> str:
    data = json.loads(text)
    data["width"] = 123456789  # replaced by 5000 digits below
    return json.dumps(data).replace("123456789", "9" * 5000, 1)


# ------------------------------------------------------------------------------------------------
# the table
# ------------------------------------------------------------------------------------------------

Case = th.Case
_fuse = th._fuse

CASES = [
    # --- a hang: the track-plane fit never returned ----------------------------------------------------
    Case("fuse-zero-normal", "hang", _fuse(_edited(summary_normals=_set(0, 0.0))),
         ("edited.npz", "frame 0's plane normals", "not unit vectors")),
    Case("fuse-pair-translation-1e308", "hang", _fuse(_edited(pair_pose=_set((0, 0, 3), 1e308))),
         ("edited.npz", "pair (0, 1)'s cam_a_from_cam_b's translation", "outside")),
    # --- saved predictions not validated: exit 1 or 0 before --------------------------------------------
    Case("fuse-K-zeros", "predictions", _fuse(_edited(K=np.zeros((3, 3)))), ("edited.npz", "K", "must be positive")),
    Case("fuse-K-2x2", "predictions", _fuse(_edited(K=np.eye(2) * 50)),
         ("edited.npz", "the array K has shape (2, 2), expected (3, 3)")),
    Case("fuse-K-nan", "predictions", _fuse(_edited(K=_set((0, 0), np.nan))), ("edited.npz", "K", "non-finite")),
    Case("fuse-K-negative-focal", "predictions", _fuse(_edited(K=_set((1, 1), -50.0))),
         ("edited.npz", "focal lengths must be positive")),
    Case("fuse-width-negative", "predictions", _fuse(_meta_edited(lambda m: m.__setitem__("width", -64))),
         ("edited.npz", "-64x48", "at least 8 pixels")),
    Case("fuse-width-1e30", "predictions", _fuse(_meta_edited(lambda m: m.__setitem__("width", 1e30))),
         ("edited.npz", "width must be an integer", "1e+30")),
    Case("fuse-duplicate-names", "predictions",
         _fuse(_meta_edited(lambda m: m["names"].__setitem__(2, m["names"][0]))),
         ("edited.npz", "frame 2's name '000000.png' repeats frame 0", "unique")),
    Case("fuse-gt-poses-wrong-count", "predictions", _fuse(_edited(gt_world_from_cam=lambda g: g[:2])),
         ("edited.npz", "gt_world_from_cam has shape (2, 4, 4), expected (3, 4, 4)")),
    Case("fuse-gt-poses-wrong-shape", "predictions", _fuse(_edited(gt_world_from_cam=lambda g: g[:, :3, :3])),
         ("edited.npz", "gt_world_from_cam has shape (3, 3, 3)")),
    Case("fuse-gt-pose-not-rigid", "predictions", _fuse(_edited(gt_world_from_cam=_set((1, 0, 0), 3.0))),
         ("edited.npz", "frame 1's gt_world_from_cam is not a rigid transform")),
    Case("fuse-pair-pose-3x3", "predictions", _fuse(_edited(pair_pose=lambda p: p[:, :3, :3])),
         ("edited.npz", "pair_pose has shape (2, 3, 3), expected (2, 4, 4)")),
    Case("fuse-normals-2-columns", "predictions", _fuse(_edited(summary_normals=lambda n: n[:, :2])),
         ("edited.npz", "summary_normals has shape (33, 2), expected (any, 3)")),
    Case("fuse-integer-array-as-float", "predictions", _fuse(_edited(summary_planes=lambda c: c + 0.5)),
         ("edited.npz", "summary_planes is float64, expected int64")),
    Case("fuse-meta-wrong-type", "predictions", _fuse(_meta_edited(lambda m: m.__setitem__("verified", "no"))),
         ("edited.npz", "'verified' must be true or false, got str")),
    Case("fuse-meta-extra-pairs-not-a-list", "predictions",
         _fuse(_meta_edited(lambda m: m.update(verified=True, options=m["options"] | {"extra_pairs": 5}))),
         ("edited.npz", "extra_pairs must be frame offsets >= 2")),
    Case("fuse-meta-nested-200000-deep", "predictions", _fuse(_deep_meta), ("edited.npz", "nests deeper than 32")),
    Case("fuse-member-not-npy", "predictions", _fuse(_renamed_member),
         ("renamed.npz", "the member 'K' is not a .npy array")),
    Case("fuse-corrupt-compressed-member", "predictions", _fuse(_corrupt_deflate),
         ("corrupt.npz", "'summary_normals.npy' is corrupt")),
    Case("fuse-bad-crc-on-the-metadata", "predictions", _fuse(_bad_crc_on_meta),
         ("crc.npz", "'meta.npy' is corrupt", "CRC")),
    Case("fuse-npy-header-claims-800-gb", "predictions", _fuse(_npy_header_claims),
         ("header.npz", "'summary_offsets.npy' is corrupt", "its header says (100000000000,)")),
    Case("fuse-directory-claims-2.3-gb", "predictions", _fuse(_claims_2_3_gb),
         ("edited.npz", "unpack to 2300 MB", "zip bomb")),
    # --- scene.json read by export-colmap: exit 1 before --------------------------------------------------
    Case("export-width-5000-digits", "scene-json", _scene_text(_huge_width_digits),
         ("scene.json", "not valid JSON", "4300 digits")),
    Case("export-width-10-to-the-30", "scene-json", th._export(lambda d: d.__setitem__("width", 10**30)),
         ("scene.json width", "integer in [1, 64000000]")),
]


def _alarm(signum, frame):
    raise TimeoutError("no answer in time: a loop without a bound")


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile_input_round2(case, inputs, tmp_path, capsys, monkeypatch):
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(120)  # the code before issue 28 never returned on the "hang" cases
    try:
        th.test_hostile_input(case, inputs, tmp_path, capsys, monkeypatch)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def test_every_round2_class_is_covered():
    assert {c.cls for c in CASES} == {"hang", "predictions", "scene-json"}


# ------------------------------------------------------------------------------------------------
# beyond the table
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("normal", [[0.0, 0.0, 0.0], [np.nan, 0.0, 1.0]], ids=["zero", "nan"])
def test_the_track_plane_fit_ends_on_degenerate_normals(normal):
    """The library below the reader: every observation still lands in one track (the loop shrinks each round)."""
    from seqplanes.fusion.merge import merge_track_planes, robust_plane
    from seqplanes.types import FrameSummary

    summaries = [FrameSummary(K=np.eye(3), width=8, height=8, normals=np.array([normal, [0, 0, 1.0]]),
                              offsets=np.array([1.0, 1.0]), weights=np.ones(2), outlines=(), colors=np.zeros((2, 3)))
                 for _ in range(3)]
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(60)
    try:
        _, _, inl = robust_plane(np.array([normal] * 3), np.ones(3), np.ones(3))
        merged = merge_track_planes([((0, 0), (1, 0), (2, 0)), ((0, 1), (1, 1))], summaries, np.stack([np.eye(4)] * 3))
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert inl.any()
    assert sorted(o for t in merged for o in t.observations) == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0)]


def test_a_zip_bomb_is_refused_from_the_directory_before_any_member_is_read(inputs, tmp_path, monkeypatch):
    from seqplanes.io.predictions import read_predictions

    path = _claims_2_3_gb(inputs, tmp_path)

    def must_not_open(*args, **kwargs):
        raise AssertionError("a member was opened before the sizes were checked")

    monkeypatch.setattr(zipfile.ZipFile, "open", must_not_open)
    with pytest.raises(InputError, match="zip bomb"):
        read_predictions(path)


def test_a_real_zip_bomb_is_refused_without_memory_growing(inputs, tmp_path):
    """400 MB of zeros in 400 kB (planes_depth): the peak memory of the reading process stays where it was (the
    code before issue 28 unpacked it all, and memory followed)."""
    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(head, {"descr": "<f4", "fortran_order": False, "shape": (100_000_000,)})
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name, data in _members(inputs.predictions):
            if name != "planes_depth.npy":
                zf.writestr(name, data)
        with zf.open("planes_depth.npy", "w", force_zip64=True) as f:
            f.write(head.getvalue())
            for _ in range(100):
                f.write(bytes(4_000_000))
    assert bomb.stat().st_size < 2_000_000
    code = ("import resource, sys\n"
            "from seqplanes.errors import InputError\n"
            "from seqplanes.io.predictions import read_predictions\n"
            "before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            "try:\n"
            f"    read_predictions({str(bomb)!r})\n"
            "except InputError as e:\n"
            "    print(e, file=sys.stderr)\n"
            "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert run.returncode == 0, run.stderr
    assert "zip bomb" in run.stderr
    assert int(run.stdout.split()[-1]) < 50, f"peak memory grew by {run.stdout.strip()} MB"


def test_predictions_written_and_read_back_hold_no_pickles_and_read_the_same(inputs, tmp_path):
    """The reader's checks accept what the writer writes (round trip), NaN evidence (not measured) included."""
    from seqplanes.io.predictions import read_predictions, write_predictions

    p = read_predictions(inputs.predictions)
    again = read_predictions(write_predictions(p, tmp_path / "again.npz"))
    assert again.names == p.names and again.width == p.width and len(again.pairs) == len(p.pairs)
    np.testing.assert_array_equal(again.K, p.K)
    assert len(again.frame_planes) == len(p.frame_planes) == p.num_frames
    with zipfile.ZipFile(tmp_path / "again.npz") as zf:
        assert all(n.endswith(".npy") for n in zf.namelist())


def test_scene_json_is_never_written_with_nan(tmp_path):
    """A NaN that reached the writer (a bug upstream: inputs are validated) raises and writes nothing, instead of a
    scene.json with a literal NaN that is no JSON."""
    from test_fuzz_readers import SCENE

    from seqplanes.io.scene_json import scene_from_dict, write_scene_json

    scene = scene_from_dict(SCENE, "scene.json")
    write_scene_json(scene, tmp_path / "good.json")
    json.loads((tmp_path / "good.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in scene.json"))
    K = scene.K.copy()
    K[0, 2] = np.nan
    with pytest.raises(ValueError, match="K has non-finite values"):
        write_scene_json(replace(scene, K=K), tmp_path / "nan.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.json"]


class _CountedName(str):
    """A frame name that counts how often it is compared or hashed."""

    calls = 0

    def __eq__(self, other):
        _CountedName.calls += 1
        return str.__eq__(self, other)

    def __hash__(self):
        _CountedName.calls += 1
        return str.__hash__(self)


def test_the_scene_json_reader_checks_names_in_linear_time():
    """The duplicate-name check compared every name with every earlier one (40 000 frames: 22 s); now a few
    operations per name, counted rather than timed so a loaded machine cannot make it flaky."""
    from seqplanes.io.scene_json import FORMAT, scene_from_dict

    n = 3000
    data = {"format": FORMAT, "K": [[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]], "width": 64, "height": 48,
            "frames": [{"index": i, "name": _CountedName(f"{i:06d}.png"), "world_from_cam": np.eye(4).tolist()}
                       for i in range(n)], "pairs": [], "tracks": []}
    _CountedName.calls = 0
    scene = scene_from_dict(data, "scene.json")
    assert scene.num_frames == n
    assert _CountedName.calls <= 4 * n, f"{_CountedName.calls} comparisons for {n} names"
