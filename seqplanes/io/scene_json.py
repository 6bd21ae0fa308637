"""``scene.json``: the serialised ``types.Scene`` (docs/formats.md, ``"format": "seqplanes.scene/1"``), writer and
reader. Required fields are exactly the contract's; everything else (colours, extents, timings, info) is optional.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from seqplanes.errors import InputError
from seqplanes.io.atomic import write_json_atomic
from seqplanes.types import PairPrediction, PlaneTrack, PoseEvidence, Scene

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


def _matrix(T: np.ndarray) -> list:
    return np.asarray(T, dtype=np.float64).tolist()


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
    gt = scene.gt_world_from_cam
    frames = []
    for i, name in enumerate(scene.names):
        f = {"index": i, "name": name, "world_from_cam": _matrix(scene.world_from_cam[i])}
        if gt is not None and np.all(np.isfinite(gt[i])):
            f["gt_world_from_cam"] = _matrix(gt[i])
        frames.append(f)
    pairs = [
        {
            "a": int(p.a),
            "b": int(p.b),
            "cam_a_from_cam_b": _matrix(p.cam_a_from_cam_b),
            "matches": np.asarray(p.matches, dtype=np.int64).reshape(-1, 2).tolist(),
            "match_scores": np.asarray(p.match_scores, dtype=np.float64).reshape(-1).tolist(),
        } | ({} if p.evidence is None else {"pose": _evidence_to_dict(p.evidence)})
        for p in scene.pairs
    ]
    tracks = []
    for t in scene.tracks:
        d = {
            "track_id": int(t.track_id),
            "normal": np.asarray(t.normal, dtype=np.float64).tolist(),
            "offset": float(t.offset),
            "observations": [[int(i), int(k)] for i, k in t.observations],
            "area_m2": float(t.area_m2),
            "color": np.asarray(t.color, dtype=np.uint8).reshape(3).tolist(),
        }
        if geometry:
            d["vertices"] = np.asarray(t.vertices, dtype=np.float64).reshape(-1, 3).tolist()
            d["faces"] = np.asarray(t.faces, dtype=np.int64).reshape(-1, 3).tolist()
            if t.vertex_colors is not None:
                d["vertex_colors"] = np.asarray(t.vertex_colors, dtype=np.uint8).reshape(-1, 3).tolist()
        tracks.append(d)
    out = {
        "format": FORMAT,
        "K": _matrix(scene.K),
        "width": int(scene.width),
        "height": int(scene.height),
        "frames": frames,
        "pairs": pairs,
        "tracks": tracks,
    }
    if scene.timings:
        out["timings"] = _plain(scene.timings)
    if scene.info:
        out["info"] = _plain(scene.info)
    return out


def write_scene_json(scene: Scene, path: str | Path) -> Path:
    """Write ``scene`` to ``path`` atomically; returns the path."""
    path = Path(path)
    write_json_atomic(path, scene_to_dict(scene))
    return path


# --------------------------------------------------------------------------------------------------
# reader
# --------------------------------------------------------------------------------------------------


def _array(value, shape: tuple, where: str, dtype=np.float64) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise InputError(f"{where} is not an array of numbers") from None
    if len(shape) == a.ndim and all(s in (-1, d) for s, d in zip(shape, a.shape)):
        return a
    if a.size == 0 and shape[-1] != -1:
        return a.reshape((0,) + shape[1:])
    raise InputError(f"{where} has shape {a.shape}, expected {shape} (-1 = any)")


def scene_from_dict(data: dict, where: str = "scene.json") -> Scene:
    """A :class:`Scene` from a scene.json object (``frame_planes`` is empty: per-pixel planes are not stored)."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise InputError(f"{where} is not a seqplanes scene (format {got!r}, expected {FORMAT!r}); give a scene.json")
    try:
        frames = sorted(data["frames"], key=lambda f: int(f["index"]))
        names = tuple(str(f["name"]) for f in frames)
        if [int(f["index"]) for f in frames] != list(range(len(frames))):
            raise InputError(f"{where}: frame indices must run 0..{len(frames) - 1}")
        poses = np.stack([_array(f["world_from_cam"], (4, 4), f"{where} frame {f['index']} world_from_cam")
                          for f in frames]) if frames else np.zeros((0, 4, 4))
        gt = None
        if frames and all("gt_world_from_cam" in f for f in frames):
            gt = np.stack([_array(f["gt_world_from_cam"], (4, 4), f"{where} gt_world_from_cam") for f in frames])
        pairs = tuple(
            PairPrediction(
                a=int(p["a"]),
                b=int(p["b"]),
                cam_a_from_cam_b=_array(p["cam_a_from_cam_b"], (4, 4), f"{where} pair {p['a']}-{p['b']} pose"),
                matches=_array(p.get("matches", []), (-1, 2), f"{where} pair matches", np.int64),
                match_scores=_array(
                    p.get("match_scores", [1.0] * len(p.get("matches", []))), (-1,), f"{where} pair scores"
                ),
                evidence=_evidence_from_dict(p.get("pose"), f"{where} pair {p['a']}-{p['b']} pose"),
            )
            for p in data["pairs"]
        )
        tracks = []
        for t in data["tracks"]:
            tag = f"{where} track {t.get('track_id')}"
            vc = t.get("vertex_colors")
            tracks.append(
                PlaneTrack(
                    track_id=int(t["track_id"]),
                    normal=_array(t["normal"], (3,), f"{tag} normal"),
                    offset=float(t["offset"]),
                    observations=tuple((int(i), int(k)) for i, k in t["observations"]),
                    vertices=_array(t.get("vertices", []), (-1, 3), f"{tag} vertices"),
                    faces=_array(t.get("faces", []), (-1, 3), f"{tag} faces", np.int64),
                    color=_array(t.get("color", [200, 200, 200]), (3,), f"{tag} color", np.uint8),
                    area_m2=float(t["area_m2"]),
                    vertex_colors=None if vc is None else _array(vc, (-1, 3), f"{tag} vertex_colors", np.uint8),
                )
            )
        return Scene(
            K=_array(data["K"], (3, 3), f"{where} K"),
            width=int(data["width"]),
            height=int(data["height"]),
            names=names,
            world_from_cam=poses,
            pairs=pairs,
            tracks=tuple(tracks),
            gt_world_from_cam=gt,
            timings=dict(data.get("timings", {})),
            info=dict(data.get("info", {})),
        )
    except KeyError as e:
        raise InputError(f"{where} lacks the field {e}; it is not a complete seqplanes scene.json") from None
    except (TypeError, ValueError) as e:
        if isinstance(e, InputError):
            raise
        raise InputError(f"{where} has a malformed field ({e}); regenerate it with seqplanes reconstruct") from None


def read_scene_json(path: str | Path) -> Scene:
    """Read a scene.json written by :func:`write_scene_json` (or by hand, per docs/formats.md)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path} does not exist; give the scene.json that seqplanes reconstruct wrote") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read {path} ({e})") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path} is not valid JSON ({e}); give a scene.json written by seqplanes") from None
    return scene_from_dict(data, str(path))
