"""``scene.json``: the serialised ``types.Scene`` (docs/formats.md, ``"format": "seqplanes.scene/1"``), writer and
reader. Required fields are exactly the contract's; everything else (colours, extents, timings, info) is optional.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.io.atomic import write_bytes_atomic
from seqplanes.io.paths import read_input_text
from seqplanes.types import PLANE_SOURCES, FrameSource, PairPrediction, PlaneTrack, PoseEvidence, RunReport, Scene

FORMAT = "seqplanes.scene/1"


def scene_json_path(glb_path: str | Path) -> Path:
    """``scene.json`` beside ``scene.glb`` (same stem)."""
    return Path(glb_path).with_suffix(".json")


def _plain(obj):
    """JSON-ready copy of ``obj``: numpy arrays and scalars become lists and Python numbers; NaN/inf become None."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        v = float(obj)
        return v if math.isfinite(v) else None
    if obj is None or isinstance(obj, str | int):
        return obj
    return str(obj)


def _matrix(T: np.ndarray, what: str = "a matrix") -> list:
    """``T`` as nested lists; ``ValueError`` (a bug: inputs are validated before fusion) if any entry is not finite,
    so scene.json is always valid JSON (no NaN or Infinity)."""
    T = np.asarray(T, dtype=np.float64)
    if not np.all(np.isfinite(T)):
        raise ValueError(f"scene.json: {what} has non-finite values; the pipeline must not produce such a scene")
    return T.tolist()


_EVIDENCE_FIELDS = ("source", "reason", "num_matches", "inliers_keypoints", "inliers_network", "parallax_px",
                    "scale_m", "scale_source", "scale_points")


def _evidence_to_dict(e: PoseEvidence) -> dict:
    """A pair's ``"pose"`` object: where its pose came from and the keypoint evidence (not the matched pixels)."""
    return {k: _plain(getattr(e, k)) for k in _EVIDENCE_FIELDS}


def _evidence_from_dict(d, where: str) -> PoseEvidence | None:
    if d is None:
        return None
    if not isinstance(d, dict):
        raise InputError(f"{where} is not an object")

    def num(key, cast):
        v = d.get(key)
        return float("nan") if v is None and cast is float else cast(v if v is not None else 0)

    return PoseEvidence(source=str(d.get("source", "network")), reason=str(d.get("reason", "")),
                        num_matches=num("num_matches", int), inliers_keypoints=num("inliers_keypoints", int),
                        inliers_network=num("inliers_network", int), parallax_px=num("parallax_px", float),
                        scale_m=num("scale_m", float), scale_source=str(d.get("scale_source", "network")),
                        scale_points=num("scale_points", int))


def scene_to_dict(scene: Scene, *, geometry: bool = True) -> dict:
    """The scene.json object of ``scene``. ``geometry=False`` leaves out the per-track meshes (the GLB's extras)."""
    n = scene.num_frames
    if np.asarray(scene.world_from_cam).shape != (n, 4, 4):
        raise ValueError(f"scene.world_from_cam must be [{n}, 4, 4], got {np.asarray(scene.world_from_cam).shape}")
    if not np.all(np.isfinite(scene.world_from_cam)):
        raise ValueError("scene.world_from_cam has non-finite values; the pipeline must not produce such a scene")
    gt = scene.gt_world_from_cam
    sources = scene.frame_sources
    if sources and len(sources) != n:
        raise ValueError(f"scene.frame_sources has {len(sources)} entries for {n} frames")
    frames = []
    for i, name in enumerate(scene.names):
        f = {"index": i, "name": name, "world_from_cam": _matrix(scene.world_from_cam[i])}
        if gt is not None and np.all(np.isfinite(gt[i])):
            f["gt_world_from_cam"] = _matrix(gt[i])
        if sources:  # a video input: where in the decoded stream the frame is, and when
            f["video_frame"] = int(sources[i].video_frame)
            f["time_s"] = _matrix(sources[i].time_s, f"frame {i}'s time_s")
        frames.append(f)
    pairs = [
        {
            "a": int(p.a),
            "b": int(p.b),
            "cam_a_from_cam_b": _matrix(p.cam_a_from_cam_b, f"pair ({p.a}, {p.b})'s pose"),
            "matches": np.asarray(p.matches, dtype=np.int64).reshape(-1, 2).tolist(),
            "match_scores": _matrix(np.asarray(p.match_scores).reshape(-1), f"pair ({p.a}, {p.b})'s match scores"),
        } | ({} if p.match_voted is None else {"match_voted": np.asarray(p.match_voted, bool).reshape(-1).tolist()})
        | ({} if p.evidence is None else {"pose": _evidence_to_dict(p.evidence)})
        for p in scene.pairs
    ]
    tracks = []
    for t in scene.tracks:
        d = {
            "track_id": int(t.track_id),
            "normal": _matrix(t.normal, f"track {t.track_id}'s normal"),
            "offset": _matrix(t.offset, f"track {t.track_id}'s offset"),
            "observations": [[int(i), int(k)] for i, k in t.observations],
            "area_m2": _matrix(t.area_m2, f"track {t.track_id}'s area"),
            "color": np.asarray(t.color, dtype=np.uint8).reshape(3).tolist(),
            "source": t.source,
        }
        if t.zncc is not None:
            d["zncc"] = float(t.zncc)
        if geometry:
            d["vertices"] = _matrix(np.asarray(t.vertices).reshape(-1, 3), f"track {t.track_id}'s vertices")
            d["faces"] = np.asarray(t.faces, dtype=np.int64).reshape(-1, 3).tolist()
            if t.vertex_colors is not None:
                d["vertex_colors"] = np.asarray(t.vertex_colors, dtype=np.uint8).reshape(-1, 3).tolist()
        tracks.append(d)
    out = {
        "format": FORMAT,
        "K": _matrix(scene.K, "K"),
        "width": int(scene.width),
        "height": int(scene.height),
        "frames": frames,
        "pairs": pairs,
        "tracks": tracks,
    }
    if scene.timings:
        out["timings"] = _plain(scene.timings)
    info = scene.report.as_dict()
    if info:
        out["info"] = _plain(info)
    return out


def write_scene_json(scene: Scene, path: str | Path) -> Path:
    """Write ``scene`` to ``path`` atomically; returns the path. Strict JSON: ``ValueError`` rather than a NaN."""
    path = Path(path)
    write_bytes_atomic(path, (json.dumps(scene_to_dict(scene), indent=1, allow_nan=False) + "\n").encode())
    return path


# --------------------------------------------------------------------------------------------------
# reader
# --------------------------------------------------------------------------------------------------


def _scores_and_votes(scores: np.ndarray, voted, tag: str) -> tuple[np.ndarray, np.ndarray | None]:
    """A pair's ``(match_scores, match_voted)``. Older files have no ``"match_voted"`` and wrote a keypoint-voted
    match's score as 1 + its vote share (up to 2): read as that share, voted (docs/formats.md)."""
    if voted is None:
        old_votes = scores > 1.0
        if not old_votes.any():
            return scores, None
        return np.where(old_votes, scores - 1.0, scores), old_votes
    if not isinstance(voted, list) or not all(isinstance(v, bool) for v in voted) or len(voted) != len(scores):
        raise InputError(f"{tag} match_voted must be {len(scores)} true/false values, one per match")
    return scores, np.array(voted, dtype=bool)


def _array(value, shape: tuple, where: str, dtype=np.float64) -> np.ndarray:
    """``value`` as an array of ``shape`` (-1 = any length), every entry finite (and, for integer dtypes, whole and
    within the dtype's range), else ``InputError`` naming ``where``."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{where} is not an array of numbers") from None
    if a.size == 0 and len(shape) > 1 and shape[-1] != -1:
        a = a.reshape((0,) + shape[1:])
    if not (len(shape) == a.ndim and all(s in (-1, d) for s, d in zip(shape, a.shape))):
        raise InputError(f"{where} has shape {a.shape}, expected {shape} (-1 = any)")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where} has non-finite values (NaN or inf)")
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        if np.any(a != np.round(a)) or np.any(a < info.min) or np.any(a > info.max):
            raise InputError(f"{where} must hold whole numbers in [{info.min}, {info.max}]")
        return np.asarray(value, dtype=dtype).reshape(a.shape)
    return a.astype(dtype)


def _int(value, where: str, low: int = 0, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
        span = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise InputError(f"{where} must be an integer {span}, got {value!r}")
    return value


def _finite(value, where: str, low: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or (
            low is not None and value < low):
        raise InputError(f"{where} must be a finite number{f' >= {low:g}' if low is not None else ''}, got {value!r}")
    return float(value)


def _list(value, where: str) -> list:
    if not isinstance(value, list):
        raise InputError(f"{where} must be a list, got {type(value).__name__}")
    return value


def _object(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise InputError(f"{where} must be an object, got {type(value).__name__}")
    return value


def _pose(value, where: str) -> np.ndarray:
    """A finite rigid 4x4 transform, kept exactly as written (a round trip is exact)."""
    T = _array(value, (4, 4), where)
    validate.rigid_pose(T, where, name="the pose")
    return T


def _plane_source(value, tag: str) -> str:
    if value not in PLANE_SOURCES:
        raise InputError(f"{tag} source must be one of {', '.join(PLANE_SOURCES)}, got {value!r}")
    return value


def _poses(frames: list[dict], key: str, where: str) -> np.ndarray:
    """The frames' ``key`` poses ``[n, 4, 4]``, checked all at once (one :func:`_pose` per frame cost 0.2 ms); when
    one fails, the frames are checked one by one for the message naming the first bad one."""
    try:
        T = np.asarray([f[key] for f in frames], dtype=np.float64)
        if T.shape == (len(frames), 4, 4) and np.isfinite(T).all() and validate.are_rigid(T).all():
            return T
    except (TypeError, ValueError, OverflowError):  # ragged, not numbers: told apart below
        pass
    return np.stack([_pose(f[key], f"{where} frame {f['index']} {key}") for f in frames]) if frames else \
        np.zeros((0, 4, 4))


def _frame_sources(frames: list[dict], where: str) -> tuple[FrameSource, ...]:
    """The frames' ``video_frame`` and ``time_s`` (a video input, issue 26): all or none (older files, images)."""
    given = ["video_frame" in f or "time_s" in f for f in frames]
    if not any(given):
        return ()
    if not all(given):
        raise InputError(f"{where}: frame {given.index(False)} has no video_frame / time_s but others do; give both "
                         "for every frame or for none")
    return tuple(FrameSource(video_frame=_int(f.get("video_frame"), f"{where} frame {f['index']} video_frame"),
                             time_s=_finite(f.get("time_s"), f"{where} frame {f['index']} time_s"))
                 for f in frames)


def scene_from_dict(data: dict, where: str = "scene.json") -> Scene:
    """A :class:`Scene` from a scene.json object (``frame_planes`` is empty: per-pixel planes are not stored).

    Validated fully, so nothing invalid reaches an exporter: positive integer width/height, a pinhole K with positive
    focal lengths, frame indices 0..n-1 with unique non-empty names, finite rigid poses, pairs between existing
    frames with whole-number matches and finite scores, tracks with finite planes, observations of existing frames
    and faces that index their vertices. ``InputError`` names the field."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise InputError(f"{where} is not a seqplanes scene (format {got!r}, expected {FORMAT!r}); give a scene.json")
    try:
        width = _int(data["width"], f"{where} width", low=1, high=validate.MAX_IMAGE_PIXELS)
        height = _int(data["height"], f"{where} height", low=1, high=validate.MAX_IMAGE_PIXELS)
        K = validate.intrinsics(_array(data["K"], (3, 3), f"{where} K"), where)
        frames = _frames_in_order(data, where)
        n = len(frames)
        names = _frame_names(frames, where)
        poses = _poses(frames, "world_from_cam", where)
        gt = None
        if frames and all("gt_world_from_cam" in f for f in frames):
            gt = _poses(frames, "gt_world_from_cam", where)
        sources = _frame_sources(frames, where)
        pairs = [_pair_from_dict(p, f"{where} pairs[{j}]", n)
                 for j, p in enumerate(_list(data["pairs"], f"{where} pairs"))]
        tracks = [_track_from_dict(t, j, n, where) for j, t in enumerate(_list(data["tracks"], f"{where} tracks"))]
        if len({t.track_id for t in tracks}) != len(tracks):
            raise InputError(f"{where}: track ids must be unique")
        return Scene(
            K=K,
            width=width,
            height=height,
            names=tuple(names),
            world_from_cam=poses,
            pairs=tuple(pairs),
            tracks=tuple(tracks),
            gt_world_from_cam=gt,
            timings=dict(_object(data.get("timings", {}), f"{where} timings")),
            report=RunReport.from_dict(dict(_object(data.get("info", {}), f"{where} info"))),
            frame_sources=sources,
        )
    except KeyError as e:
        raise InputError(f"{where} lacks the field {e}; it is not a complete seqplanes scene.json") from None
    except TypeError as e:  # a field of the wrong JSON type where an object was indexed
        raise InputError(f"{where} has a malformed field ({e}); regenerate it with seqplanes reconstruct") from None


def _frames_in_order(data: dict, where: str) -> list[dict]:
    """The frame objects sorted by ``index``, which must run 0..n-1, each once."""
    frames = [_object(f, f"{where} frames[{i}]") for i, f in enumerate(_list(data["frames"], f"{where} frames"))]
    n = len(frames)
    for i, f in enumerate(frames):
        _int(f["index"], f"{where} frames[{i}] index", 0, max(n - 1, 0))
    frames = sorted(frames, key=lambda f: f["index"])
    if [f["index"] for f in frames] != list(range(n)):
        raise InputError(f"{where}: frame indices must run 0..{n - 1}, each once")
    return frames


def _frame_names(frames: list[dict], where: str) -> list[str]:
    """The frames' names, non-empty strings, unique."""
    first: dict[str, int] = {}  # name -> its frame: one look-up per frame (a list's `in` made this quadratic)
    for f in frames:
        name = f["name"]
        if not isinstance(name, str) or not name:
            raise InputError(f"{where} frame {f['index']}: the name must be a non-empty string, got {name!r}")
        if first.setdefault(name, f["index"]) != f["index"]:
            raise InputError(f"{where} frame {f['index']}: the name {name!r} repeats frame {first[name]}; "
                             "frame names must be unique")
    return list(first)


def _pair_from_dict(p, tag: str, n: int) -> PairPrediction:
    """One ``pairs[j]`` object (named ``tag``) between two of the ``n`` frames."""
    p = _object(p, tag)
    a = _int(p["a"], f"{tag} a", 0, n - 1)
    b = _int(p["b"], f"{tag} b", 0, n - 1)
    if a == b:
        raise InputError(f"{tag} pairs frame {a} with itself")
    matches = _array(p.get("matches", []), (-1, 2), f"{tag} matches", np.int64)
    if np.any(matches < 0):
        raise InputError(f"{tag} matches must be plane indices >= 0")
    scores = _array(p.get("match_scores", [1.0] * len(matches)), (-1,), f"{tag} match_scores")
    if len(scores) != len(matches):
        raise InputError(f"{tag} has {len(matches)} matches but {len(scores)} match_scores")
    scores, voted = _scores_and_votes(scores, p.get("match_voted"), tag)
    return PairPrediction(a=a, b=b, cam_a_from_cam_b=_pose(p["cam_a_from_cam_b"], f"{tag} pose"),
                          matches=matches, match_scores=scores, match_voted=voted,
                          evidence=_evidence_from_dict(p.get("pose"), f"{tag} pose"))


def _track_from_dict(t, j: int, n: int, where: str) -> PlaneTrack:
    """One ``tracks[j]`` object: a finite plane, observations of the ``n`` frames, a mesh whose faces index its
    vertices."""
    t = _object(t, f"{where} tracks[{j}]")
    tag = f"{where} track {t.get('track_id', j)!r}"
    observations = []
    for o in _list(t["observations"], f"{tag} observations"):
        if not isinstance(o, list) or len(o) != 2:
            raise InputError(f"{tag} observations must be [frame, plane] pairs, got {o!r}")
        observations.append((_int(o[0], f"{tag} observation frame", 0, n - 1),
                             _int(o[1], f"{tag} observation plane")))
    vertices = _array(t.get("vertices", []), (-1, 3), f"{tag} vertices")
    faces = _array(t.get("faces", []), (-1, 3), f"{tag} faces", np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise InputError(f"{tag} faces index vertices outside 0..{len(vertices) - 1}")
    vc = t.get("vertex_colors")
    vc = None if vc is None else _array(vc, (-1, 3), f"{tag} vertex_colors", np.uint8)
    if vc is not None and len(vc) != len(vertices):
        raise InputError(f"{tag} has {len(vertices)} vertices but {len(vc)} vertex_colors")
    return PlaneTrack(
        track_id=_int(t["track_id"], f"{tag} track_id"),
        normal=_array(t["normal"], (3,), f"{tag} normal"),
        offset=_finite(t["offset"], f"{tag} offset"),
        observations=tuple(observations),
        vertices=vertices,
        faces=faces,
        color=_array(t.get("color", [200, 200, 200]), (3,), f"{tag} color", np.uint8),
        area_m2=_finite(t["area_m2"], f"{tag} area_m2", low=0.0),
        vertex_colors=vc,
        source=_plane_source(t.get("source", "network"), tag),
        zncc=None if t.get("zncc") is None else _finite(t["zncc"], f"{tag} zncc", low=-1.0),
    )


def read_scene_json(path: str | Path) -> Scene:
    """Read a scene.json written by :func:`write_scene_json` (or by hand, per docs/formats.md)."""
    path = Path(path)
    text = read_input_text(path, "scene file", "give the scene.json that seqplanes reconstruct wrote")
    try:
        data = json.loads(text)
    except ValueError as e:  # JSONDecodeError, or an integer of more than 4300 digits
        raise InputError(f"{path} is not valid JSON ({e}); give a scene.json written by seqplanes") from None
    except RecursionError:
        raise InputError(f"{path} is nested too deeply to be a scene.json") from None
    return scene_from_dict(data, str(path))
