"""Property-based fuzz of the readers of user files (issue 13): cameras.json, planes.json, pairs.json, intrinsics
files, scene.json, weights metadata and TUM pose files; and (issue 28) saved predictions files. Whatever the input, a
reader either parses it or raises our ``InputError``; any other exception is a bug this test reports.

Each property draws ``EXAMPLES`` inputs (150 in CI: 10 properties x 150 + 15 weights files + 30 fused predictions =
1545 examples), some from random text or JSON, most as small mutations of a valid file, which reach the deeper
checks. CI runs are repeatable (derandomized); to fuzz harder run
``SEQPLANES_FUZZ_EXAMPLES=5000 SEQPLANES_FUZZ_RANDOM=1 pytest tests/test_fuzz_readers.py``.
"""

from __future__ import annotations

import copy
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from seqplanes.errors import InputError

EXAMPLES = int(os.environ.get("SEQPLANES_FUZZ_EXAMPLES", "150"))
DERANDOMIZE = not os.environ.get("SEQPLANES_FUZZ_RANDOM")  # set it to draw new inputs each run
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=DERANDOMIZE,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# JSON values (NaN and infinities included: Python's json reads them)
scalars = (st.none() | st.booleans() | st.integers(min_value=-(2**70), max_value=2**70)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12))
json_values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=5)
                           | st.dictionaries(st.text(max_size=10), inner, max_size=5), max_leaves=25)
numbers = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10**6, 10**6)
           | st.floats(min_value=-2000, max_value=2000))
number_text = numbers.map(repr) | st.sampled_from(["nan", "inf", "-inf", "1e400", "0x10", "1_000", "", "+", "--1"])


def parses_or_input_error(read, *args) -> None:
    try:
        read(*args)
    except InputError:
        pass


def _paths(obj, prefix=()):
    """Every location inside a JSON object, as key/index tuples."""
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        yield (*prefix, k)
        yield from _paths(v, (*prefix, k))


@st.composite
def mutated(draw, base: dict, max_changes: int = 3):
    """``base`` with 1..max_changes locations replaced by a JSON value (often a near miss), deleted, or duplicated
    (list entries)."""
    obj = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, max_changes))):
        locations = list(_paths(obj))
        if not locations:
            break
        path = draw(st.sampled_from(locations))
        parent = obj
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        action = draw(st.sampled_from(["replace", "replace", "nudge", "delete", "duplicate"]))
        old = parent[key]
        if action == "delete":
            del parent[key]
        elif action == "duplicate" and isinstance(parent, list):
            parent.append(copy.deepcopy(old))
        elif action == "nudge" and isinstance(old, int | float) and not isinstance(old, bool):
            parent[key] = draw(st.sampled_from([-old, old * 1e9, old + 0.5, float("nan"), float("inf"), 0, -1]))
        else:
            parent[key] = draw(json_values)
    return obj


# ------------------------------------------------------------------------------------------------
# cameras.json
# ------------------------------------------------------------------------------------------------

IMAGES = ("000000.png", "000001.png", "000002.png")


def _pose(i: int) -> list:
    from seqplanes import geometry

    return geometry.make_pose(geometry.so3_exp(np.array([0.1 * i, 0.2, 0.0])), [i, 0.0, 0.5]).tolist()


CAMERAS = {"width": 64, "height": 48, "K": [[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]],
           "frames": [{"name": n, "world_from_cam": _pose(i)} for i, n in enumerate(IMAGES)]}


@FUZZ
@given(st.one_of(json_values, mutated(CAMERAS), mutated(CAMERAS, 1)))
def test_cameras_json(data):
    from seqplanes.io.sequence_folder import parse_cameras_json

    parses_or_input_error(parse_cameras_json, data, "cameras.json", IMAGES)


@FUZZ
@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode)
       | mutated(CAMERAS).map(lambda d: json.dumps(d).encode()))
def test_cameras_json_file_bytes(raw):
    from seqplanes.io.sequence_folder import read_cameras_json

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cameras.json"
        path.write_bytes(raw)
        parses_or_input_error(read_cameras_json, path, IMAGES)


def test_valid_cameras_json_parses():
    from seqplanes.io.sequence_folder import parse_cameras_json

    out = parse_cameras_json(CAMERAS, "cameras.json", IMAGES)
    assert sorted(out.poses) == list(IMAGES) and out.frame_names == IMAGES


# ------------------------------------------------------------------------------------------------
# planes.json and pairs.json of a sequence folder (io.sequence_folder: read by the datasets and the oracle)
# ------------------------------------------------------------------------------------------------

PLANES = {"format": "seqplanes.synth/1",
          "planes": [{"id": 1, "normal": [0.0, 0.0, 1.0], "offset": 0.0, "kind": "floor"},
                     {"id": 2, "normal": [0.6, 0.8, 0.0], "offset": 2.5, "kind": "wall", "object": "room"}]}
PAIRS = {"mode": "video", "pairs": [{"a": 0, "b": 1, "overlap": 0.8, "plane_ids": [1, 2]},
                                    {"a": 1, "b": 2, "overlap": 0.75}]}


def _json_bytes(base: dict):
    return (st.binary(max_size=300) | st.text(max_size=300).map(str.encode)
            | mutated(base).map(lambda d: json.dumps(d).encode()))


@FUZZ
@given(st.one_of(json_values, mutated(PLANES), mutated(PLANES, 1)))
def test_planes_json(data):
    from seqplanes.io.sequence_folder import parse_planes_json

    parses_or_input_error(parse_planes_json, data, "planes.json")


@FUZZ
@given(st.one_of(json_values, mutated(PAIRS), mutated(PAIRS, 1)))
def test_pairs_json(data):
    from seqplanes.io.sequence_folder import parse_pairs_json

    parses_or_input_error(parse_pairs_json, data, "pairs.json", len(IMAGES))


@FUZZ
@given(_json_bytes(PLANES), _json_bytes(PAIRS))
def test_planes_and_pairs_json_file_bytes(planes_raw, pairs_raw):
    from seqplanes.io.sequence_folder import read_pairs_json, read_planes_json, read_sequence_folder

    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        (root / "rgb").mkdir()
        for name in IMAGES:
            (root / "rgb" / name).write_bytes(b"")
        (root / "cameras.json").write_text(json.dumps(CAMERAS))
        (root / "planes.json").write_bytes(planes_raw)
        (root / "pairs.json").write_bytes(pairs_raw)
        parses_or_input_error(read_planes_json, root)
        parses_or_input_error(read_pairs_json, read_sequence_folder(root))


def test_valid_planes_and_pairs_json_parse():
    from seqplanes.io.sequence_folder import parse_pairs_json, parse_planes_json

    planes = parse_planes_json(PLANES, "planes.json")
    assert sorted(planes) == [1, 2] and planes[2][1] == 2.5 and planes[2][0].tolist() == [0.6, 0.8, 0.0]
    assert parse_pairs_json(PAIRS, "pairs.json", 3) == {(0, 1): 0.8, (1, 2): 0.75}


# ------------------------------------------------------------------------------------------------
# intrinsics files
# ------------------------------------------------------------------------------------------------

separators = st.sampled_from([" ", ",", ", ", "\t", ";", "  "])


@st.composite
def intrinsics_text(draw):
    """Rows of numbers with separators, brackets, comments, in the layouts people write."""
    rows = draw(st.lists(st.lists(number_text, min_size=1, max_size=5), min_size=1, max_size=4))
    sep = draw(separators)
    brackets = draw(st.booleans())
    lines = [("[" if brackets else "") + sep.join(r) + ("]" if brackets else "") for r in rows]
    joiner = draw(st.sampled_from(["\n", "\r\n", ", " if brackets else "\n"]))
    text = joiner.join(lines)
    if brackets and draw(st.booleans()):
        text = "[" + text + "]"
    if draw(st.booleans()):
        text = draw(st.sampled_from(["# K of the camera\n", ""])) + text + draw(st.sampled_from([" # comment", "\n"]))
    return text


@FUZZ
@given(intrinsics_text() | st.text(max_size=80))
def test_intrinsics_text(text):
    from seqplanes.io.frames import parse_intrinsics_text

    try:
        K = parse_intrinsics_text(text, "K.txt")
    except InputError:
        return
    assert K.shape == (3, 3) and np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0


def test_intrinsics_layouts():
    from seqplanes.io.frames import parse_intrinsics_text

    for text in ("500 500 320 240", "500\n500\n320\n240", "500 0 320\n0 500 240\n0 0 1",
                 "[[500, 0, 320], [0, 500, 240], [0, 0, 1]]", "500 0 320 0 500 240 0 0 1"):
        np.testing.assert_allclose(parse_intrinsics_text(text, "K.txt"), [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    for text in ("500 0\n0 500", "[[500, 0], [0, 500]]", "500 0 320 0\n500 240 0 0 1"):
        with pytest.raises(InputError, match="rows of"):
            parse_intrinsics_text(text, "K.txt")


# ------------------------------------------------------------------------------------------------
# scene.json
# ------------------------------------------------------------------------------------------------


def _scene_dict() -> dict:
    """A small valid scene.json object: 3 frames, 2 pairs, 2 tracks with meshes."""
    from seqplanes.io.scene_json import FORMAT

    return {
        "format": FORMAT, "K": [[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]], "width": 64, "height": 48,
        "frames": [{"index": i, "name": n, "world_from_cam": _pose(i), "gt_world_from_cam": _pose(i)}
                   for i, n in enumerate(IMAGES)],
        "pairs": [{"a": i, "b": i + 1, "cam_a_from_cam_b": _pose(1), "matches": [[0, 0], [1, 2]],
                   "match_scores": [0.9, 0.5]} for i in range(2)],
        "tracks": [{"track_id": t, "normal": [0, 0, 1.0], "offset": 2.0 + t, "observations": [[0, t], [1, t]],
                    "area_m2": 1.5, "color": [10, 20, 30], "vertices": [[0, 0, 2.0], [1, 0, 2], [0, 1, 2]],
                    "faces": [[0, 1, 2]], "vertex_colors": [[1, 2, 3]] * 3} for t in range(2)],
        "timings": {"encode": 0.5}, "info": {"predictor": "test"},
    }


SCENE = _scene_dict()


@FUZZ
@given(st.one_of(json_values, mutated(SCENE), mutated(SCENE, 1)))
def test_scene_json(data):
    from seqplanes.io.scene_json import scene_from_dict

    try:
        scene = scene_from_dict(data, "scene.json")
    except InputError:
        return
    # what parses is safe to export: finite rigid poses, a pinhole K, unique names
    assert np.all(np.isfinite(scene.world_from_cam)) and scene.K[0, 0] > 0 and scene.K[1, 1] > 0
    assert len(set(scene.names)) == scene.num_frames


def test_valid_scene_parses_and_exports(tmp_path):
    from seqplanes.io import colmap
    from seqplanes.io.scene_json import scene_from_dict

    scene = scene_from_dict(SCENE, "scene.json")
    assert scene.num_frames == 3 and len(scene.tracks) == 2
    colmap.write_colmap_model(scene, tmp_path / "model")


# ------------------------------------------------------------------------------------------------
# weights metadata
# ------------------------------------------------------------------------------------------------


def _metadata() -> dict:
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.weights import FORMAT

    return {"format": FORMAT, "config": ModelConfig.tiny().to_json(), "dtype": "float32", "input_size": "64x64"}


META = _metadata()


@st.composite
def mutated_metadata(draw):
    meta = dict(META)
    config = mutated(json.loads(META["config"]), 2)
    choice = draw(st.sampled_from(["config", "config", "config", "field", "drop"]))
    if choice == "config":
        meta["config"] = json.dumps(draw(config))
    elif choice == "field":
        key = draw(st.sampled_from(sorted(meta)))
        meta[key] = draw(st.text(max_size=20) | number_text | st.sampled_from(["64x", "0x0", "-32x64", "1e9x32",
                                                                                 "float64", "{}", "[]"]))
    else:
        del meta[draw(st.sampled_from(sorted(meta)))]
    return meta


@FUZZ
@given(mutated_metadata() | st.dictionaries(st.text(max_size=8), st.text(max_size=20), max_size=4))
def test_weights_metadata(meta):
    from seqplanes.model.weights import check_metadata

    parses_or_input_error(check_metadata, meta, "w.safetensors")


@settings(max_examples=max(10, EXAMPLES // 10), deadline=None, database=None, derandomize=DERANDOMIZE)
@given(st.binary(min_size=0, max_size=200))
def test_weights_file_bytes(raw):
    from seqplanes.model import weights

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "w.safetensors"
        path.write_bytes(raw)
        parses_or_input_error(weights.read_metadata, path)
        parses_or_input_error(weights.load, path)


# ------------------------------------------------------------------------------------------------
# TUM pose files
# ------------------------------------------------------------------------------------------------


@st.composite
def tum_text(draw):
    lines = []
    for _ in range(draw(st.integers(0, 5))):
        kind = draw(st.sampled_from(["pose", "pose", "numbers", "comment", "blank"]))
        if kind == "pose":
            q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
            q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-6 else np.array([0, 0, 0, 1.0])
            t = draw(st.floats(0, 10) | st.sampled_from([0.0, 1.0]))  # repeated timestamps happen
            lines.append(" ".join(repr(float(v)) for v in [t, 1, 2, 3, *q]))
        elif kind == "numbers":
            lines.append(draw(separators).join(draw(st.lists(number_text, max_size=9))))
        elif kind == "comment":
            lines.append("# timestamp tx ty tz qx qy qz qw")
        else:
            lines.append("")
    return "\n".join(lines)


@FUZZ
@given(tum_text() | st.text(max_size=100))
def test_tum_poses(text):
    from seqplanes.io.frames import parse_tum_poses

    try:
        poses = parse_tum_poses(text, "poses.txt")
    except InputError:
        return
    for t, T in poses.items():
        assert math.isfinite(t) and T.shape == (4, 4) and np.all(np.isfinite(T))
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)


# ------------------------------------------------------------------------------------------------
# saved predictions (seqplanes fuse FILE.npz), issue 28
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def saved_predictions(tmp_path_factory) -> Path:
    """The predictions file of an oracle reconstruction of 3 synthetic 64x48 frames (kept frame planes, ground-truth
    poses)."""
    from seqplanes import cli
    from seqplanes.synth.writer import synth_dataset

    root = tmp_path_factory.mktemp("fuzz_predictions")
    seq = synth_dataset(root / "data", sequences=1, frames=3, mode="video", size=(64, 48), seed=3)[0]
    out = root / "scene" / "predictions.npz"
    assert cli.main(["reconstruct", str(seq), "-o", str(root / "scene" / "scene.glb"), "--oracle", "-q",
                     "--save-predictions", str(out)]) == 0
    return out


def _alarm(signum, frame):
    raise TimeoutError("the reader or fusion did not answer within 120 s")


def read_or_refuse(path: Path, fuse: bool = False):
    """``read_predictions(path)`` (then ``pipeline.fuse`` when ``fuse``): a result or an ``InputError`` of one line
    naming the file, within 120 s; anything else fails the property."""
    import signal

    from seqplanes import pipeline
    from seqplanes.io.predictions import read_predictions

    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(120)
    try:
        predictions = read_predictions(path)
        if fuse:
            pipeline.fuse(predictions)
    except InputError as e:
        assert "\n" not in str(e) and str(path) in str(e), str(e)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


@st.composite
def damaged_bytes(draw, raw: bytes) -> bytes:
    """``raw`` truncated, or with 1-8 bytes changed (anywhere: local headers, compressed data, the directory)."""
    data = bytearray(raw)
    if draw(st.booleans()):
        return bytes(data[: draw(st.integers(0, len(data) - 1))])
    for _ in range(draw(st.integers(1, 8))):
        at = draw(st.integers(0, len(data) - 1) | st.integers(max(0, len(data) - 200), len(data) - 1))
        data[at] = draw(st.integers(0, 255))
    return bytes(data)


def test_predictions_file_bytes(saved_predictions):
    raw = saved_predictions.read_bytes()

    @FUZZ
    @given(damaged_bytes(raw))
    def check(damaged):
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "p.npz"
            path.write_bytes(damaged)
            read_or_refuse(path)

    check()


_SPECIAL = st.sampled_from([0.0, -1.0, 0.5, np.nan, np.inf, -np.inf, 1e308, -1e308, 1e-300, 2**62, 255.0, 1e9])


@st.composite
def edited_arrays(draw, arrays: dict) -> dict:
    """The decoded arrays with one or two edits: an entry set to a special value, an array cut, reshaped, recast,
    pickled or removed, or the metadata JSON mutated."""
    arrays = dict(arrays)
    for _ in range(draw(st.integers(1, 2))):
        key = draw(st.sampled_from(sorted(arrays)))
        a = arrays[key]
        action = draw(st.sampled_from(["value", "value", "value", "cut", "reshape", "recast", "pickle", "remove",
                                       "meta", "meta"]))
        if action == "meta" or key == "meta":
            meta = json.loads(str(arrays["meta"][()]))
            arrays["meta"] = np.array(json.dumps(draw(mutated(meta, 2))))
        elif action == "value" and a.size:
            a = a.astype(np.float64) if a.dtype.kind in "iub" and draw(st.booleans()) else a.copy()
            value = draw(_SPECIAL) if a.dtype.kind == "f" else draw(st.integers(-2, 2**40))
            with np.errstate(all="ignore"):
                a.reshape(-1)[draw(st.integers(0, a.size - 1))] = np.array(value).astype(a.dtype)  # wraps
            arrays[key] = a
        elif action == "cut" and a.ndim:
            arrays[key] = a[: draw(st.integers(0, max(len(a) - 1, 0)))]
        elif action == "reshape":
            arrays[key] = a.reshape(-1) if a.ndim != 1 else a.reshape(1, -1)
        elif action == "recast":
            with np.errstate(all="ignore"):
                arrays[key] = a.astype(draw(st.sampled_from([np.float32, np.int8, np.bool_, np.complex64, "U3"])))
        elif action == "pickle":
            arrays[key] = np.array([a], dtype=object)
        elif action == "remove":
            del arrays[key]
    return arrays


def test_predictions_arrays(saved_predictions):
    """Edited arrays written back as an .npz: read, and what reads is fused (no hang, no error but InputError)."""
    with np.load(saved_predictions) as z:
        arrays = {k: z[k] for k in z.files}

    @settings(FUZZ, max_examples=max(10, EXAMPLES // 5))
    @given(edited_arrays(arrays))
    def check(edited):
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "p.npz"
            np.savez_compressed(path, **edited)  # pickles allowed here: the reader must refuse them
            read_or_refuse(path, fuse=True)

    check()


def test_the_saved_predictions_read_and_fuse(saved_predictions):
    """The base of the two properties above is valid: it reads and fuses."""
    from seqplanes import pipeline
    from seqplanes.io.predictions import read_predictions

    scene = pipeline.fuse(read_predictions(saved_predictions))
    assert scene.num_frames == 3 and scene.tracks
