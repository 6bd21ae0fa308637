"""The one reader and writer of predictions files (``.npz``, ``seqplanes.predictions/1``, docs/formats.md).

A predictions file holds a :class:`~seqplanes.types.SequencePredictions`: what ``pipeline.predict`` made of a
sequence (per-frame summaries and planes, verified pair predictions, keypoint plane hits), so ``pipeline.fuse``
(``seqplanes fuse FILE.npz``) can re-run fusion without the network or the images. Plain numpy arrays only (read with
``allow_pickle=False``); ragged per-frame / per-pair arrays are concatenated with a length per item; strings and
options go into one JSON string, ``meta``; mask outlines are stored as WKB bytes (exact coordinates).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import shapely
from shapely.errors import ShapelyError

from seqplanes.errors import InputError
from seqplanes.io.atomic import atomic_path
from seqplanes.io.paths import refuse_special_file
from seqplanes.types import (
    FramePlanes,
    FrameSummary,
    MatchedPixels,
    PairPrediction,
    PlaneHits,
    PoseEvidence,
    SequencePredictions,
)

FORMAT = "seqplanes.predictions/1"
_EV_INT = ("num_matches", "inliers_keypoints", "inliers_network", "scale_points")
_EV_FLOAT = ("parallax_px", "scale_m")
_EV_STR = ("source", "reason", "scale_source")
_PLANE_ARRAYS = ("normals", "offsets", "scores", "query_index", "areas")


def _concat(arrays: Sequence[np.ndarray], shape: tuple[int, ...], dtype) -> np.ndarray:
    arrays = [np.asarray(a) for a in arrays]
    if not arrays:
        return np.zeros((0, *shape), dtype)
    return np.concatenate([a.reshape(-1, *shape) for a in arrays])


def _split(array: np.ndarray, lengths: np.ndarray) -> list[np.ndarray]:
    lengths = np.asarray(lengths, np.int64)
    if (lengths < 0).any():
        raise ValueError("negative lengths")
    ends = np.cumsum(lengths)
    if len(ends) and ends[-1] != len(array):
        raise ValueError(f"lengths add up to {ends[-1]}, the array holds {len(array)}")
    return np.split(array, ends[:-1]) if len(lengths) else []


def _summary_arrays(summaries: Sequence[FrameSummary]) -> dict[str, np.ndarray]:
    wkb = [shapely.to_wkb(g) for s in summaries for g in s.outlines]
    return {
        "summary_K": _concat([s.K for s in summaries], (3, 3), np.float64),
        "summary_size": np.array([(s.width, s.height) for s in summaries], np.int64).reshape(-1, 2),
        "summary_planes": np.array([s.num_planes for s in summaries], np.int64),
        "summary_normals": _concat([s.normals for s in summaries], (3,), np.float64),
        "summary_offsets": _concat([s.offsets for s in summaries], (), np.float64),
        "summary_weights": _concat([s.weights for s in summaries], (), np.float64),
        "summary_areas": _concat([s.areas for s in summaries], (), np.int64),
        "summary_colors": _concat([s.colors for s in summaries], (3,), np.float64),
        "outline_wkb": np.frombuffer(b"".join(wkb), np.uint8),
        "outline_bytes": np.array([len(b) for b in wkb], np.int64),
    }


def _planes_arrays(planes: Sequence[FramePlanes]) -> dict[str, np.ndarray]:
    out = {
        "planes_count": np.array([p.num_planes for p in planes], np.int64),
        "planes_shape": np.array([p.segmentation.shape for p in planes], np.int64).reshape(-1, 2),
        "planes_K": _concat([p.K for p in planes], (3, 3), np.float64),
        "planes_segmentation": _concat([p.segmentation for p in planes], (), np.int32),
        "planes_depth": _concat([p.depth for p in planes], (), np.float32),
    }
    for name in _PLANE_ARRAYS:
        out[f"planes_{name}"] = _concat([getattr(p, name) for p in planes], (3,) if name == "normals" else (),
                                        np.float64)
    return out


def _pair_arrays(pairs: Sequence[PairPrediction], hits: dict) -> tuple[dict[str, np.ndarray], list]:
    evidence = [p.evidence for p in pairs]
    inliers = [e.inliers if e is not None and e.inliers is not None else None for e in evidence]
    pair_hits = [hits.get((p.a, p.b)) for p in pairs]
    arrays = {
        "pair_ab": np.array([(p.a, p.b) for p in pairs], np.int64).reshape(-1, 2),
        "pair_pose": _concat([p.cam_a_from_cam_b for p in pairs], (4, 4), np.float64),
        "pair_match_count": np.array([len(np.asarray(p.matches).reshape(-1, 2)) for p in pairs], np.int64),
        "pair_matches": _concat([p.matches for p in pairs], (2,), np.int64),
        "pair_scores": _concat([p.match_scores for p in pairs], (), np.float64),
        "evidence_int": np.array([[getattr(e, k) if e else 0 for k in _EV_INT] for e in evidence],
                                 np.int64).reshape(-1, len(_EV_INT)),
        "evidence_float": np.array([[getattr(e, k) if e else np.nan for k in _EV_FLOAT] for e in evidence],
                                   np.float64).reshape(-1, len(_EV_FLOAT)),
        "inlier_count": np.array([-1 if m is None else len(m) for m in inliers], np.int64),
        "inliers_a": _concat([m.xy_a for m in inliers if m is not None], (2,), np.float64),
        "inliers_b": _concat([m.xy_b for m in inliers if m is not None], (2,), np.float64),
        "hit_pairs": np.array([h is not None for h in pair_hits], bool),
        "hit_k_a": _concat([h.k_a for h in pair_hits if h is not None], (), np.int64),
        "hit_k_b": _concat([h.k_b for h in pair_hits if h is not None], (), np.int64),
    }
    for p, h, m in zip(pairs, pair_hits, inliers):
        if h is not None and (m is None or len(h.k_a) != len(m)):
            raise ValueError(f"the plane hits of pair ({p.a}, {p.b}) are not its evidence's inliers")
    strings = [None if e is None else {k: getattr(e, k) for k in _EV_STR} for e in evidence]
    return arrays, strings


def write_predictions(predictions: SequencePredictions, path: str | Path) -> Path:
    """Write ``predictions`` to ``path`` (``.npz``, compressed) atomically; returns the path."""
    p = predictions
    pair_arrays, evidence = _pair_arrays(p.pairs, p.hits)
    track_arrays, track_evidence = _pair_arrays(p.track_pairs, {})
    meta = {"format": FORMAT, "names": list(p.names), "width": int(p.width), "height": int(p.height),
            "intrinsics_source": p.intrinsics_source, "predictor": p.predictor, "verified": bool(p.verified),
            "options": p.options, "timings": {k: float(v) for k, v in p.timings.items()}, "evidence": evidence,
            "track_evidence": track_evidence}
    arrays = {"meta": np.array(json.dumps(meta)), "K": np.asarray(p.K, np.float64),
              **_summary_arrays(p.summaries), **pair_arrays, **{f"track_{k}": v for k, v in track_arrays.items()}}
    if p.frame_planes:
        arrays |= _planes_arrays(p.frame_planes)
    if p.gt_world_from_cam is not None:
        arrays["gt_world_from_cam"] = np.asarray(p.gt_world_from_cam, np.float64)
    path = Path(path)
    with atomic_path(path, "predictions file") as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def _summaries(z, n: int) -> tuple[FrameSummary, ...]:
    counts = z["summary_planes"]
    if len(counts) != n or (counts < 0).any():
        raise ValueError(f"{len(counts)} frame summaries for {n} frames")
    geoms = shapely.from_wkb([bytes(b) for b in _split(z["outline_wkb"], z["outline_bytes"])])
    per_frame = [_split(z[f"summary_{k}"], counts) for k in ("normals", "offsets", "weights", "areas", "colors")]
    outlines = _split(np.asarray(geoms, dtype=object), counts)
    return tuple(
        FrameSummary(K=K, width=int(w), height=int(h), normals=nn, offsets=d, weights=wt, outlines=tuple(o),
                     colors=c, areas=a)
        for K, (w, h), nn, d, wt, a, c, o in zip(z["summary_K"], z["summary_size"], *per_frame, outlines, strict=True)
    )


def _frame_planes(z) -> tuple[FramePlanes, ...]:
    if "planes_count" not in z:
        return ()
    counts, shapes = z["planes_count"], z["planes_shape"]
    pixels = np.prod(shapes, axis=1) if len(shapes) else np.zeros(0, np.int64)
    seg, depth = _split(z["planes_segmentation"], pixels), _split(z["planes_depth"], pixels)
    per = {k: _split(z[f"planes_{k}"], counts) for k in _PLANE_ARRAYS}
    return tuple(
        FramePlanes(segmentation=seg[i].reshape(shapes[i]), depth=depth[i].reshape(shapes[i]), K=z["planes_K"][i],
                    **{k: per[k][i] for k in _PLANE_ARRAYS})
        for i in range(len(counts))
    )


def _pairs(z, evidence: list) -> tuple[tuple[PairPrediction, ...], dict]:
    ab = z["pair_ab"]
    matches = _split(z["pair_matches"], z["pair_match_count"])
    scores = _split(z["pair_scores"], z["pair_match_count"])
    counts = z["inlier_count"]
    with_inliers = np.maximum(counts, 0)
    xy_a, xy_b = _split(z["inliers_a"], with_inliers), _split(z["inliers_b"], with_inliers)
    hit_counts = np.where(z["hit_pairs"], with_inliers, 0)
    k_a, k_b = _split(z["hit_k_a"], hit_counts), _split(z["hit_k_b"], hit_counts)
    if len(evidence) != len(ab):
        raise ValueError(f"{len(evidence)} evidence entries for {len(ab)} pairs")
    pairs, hits = [], {}
    for i, (a, b) in enumerate(ab.tolist()):
        ev = None
        if evidence[i] is not None:
            inl = MatchedPixels(xy_a[i], xy_b[i]) if counts[i] >= 0 else None
            ev = PoseEvidence(**{k: str(evidence[i][k]) for k in _EV_STR},
                              **dict(zip(_EV_INT, (int(v) for v in z["evidence_int"][i]))),
                              **dict(zip(_EV_FLOAT, (float(v) for v in z["evidence_float"][i]))), inliers=inl)
            if z["hit_pairs"][i]:
                if inl is None:
                    raise ValueError(f"pair ({a}, {b}) has plane hits but no inliers")
                hits[(a, b)] = PlaneHits(a, b, inl, k_a[i], k_b[i])
        pairs.append(PairPrediction(a=a, b=b, cam_a_from_cam_b=z["pair_pose"][i], matches=matches[i],
                                    match_scores=scores[i], evidence=ev))
    return tuple(pairs), hits


def _check(p: SequencePredictions) -> None:
    """What fusion relies on: pairs of two frames in range, matches and hits naming planes of those frames."""
    n = p.num_frames
    planes = [s.num_planes for s in p.summaries]
    for pair in p.pairs:
        if not (0 <= pair.a < pair.b < n):
            raise ValueError(f"pair ({pair.a}, {pair.b}) does not name two frames of {n} in order")
        m = np.asarray(pair.matches)
        if len(m) and (m.min() < 0 or m[:, 0].max() >= planes[pair.a] or m[:, 1].max() >= planes[pair.b]):
            raise ValueError(f"pair ({pair.a}, {pair.b}) matches planes its frames do not have")
        if not np.isfinite(pair.cam_a_from_cam_b).all() or not np.isfinite(pair.match_scores).all():
            raise ValueError(f"pair ({pair.a}, {pair.b}) has non-finite values")
    for pair in p.track_pairs:
        if not (0 <= pair.a < pair.b < n) or not np.isfinite(pair.cam_a_from_cam_b).all():
            raise ValueError(f"track pair ({pair.a}, {pair.b}) does not name two frames of {n} in order, or is not "
                             "finite")
    for (a, b), h in p.hits.items():
        if (h.k_a >= planes[a]).any() or (h.k_b >= planes[b]).any():
            raise ValueError(f"the plane hits of pair ({a}, {b}) name planes its frames do not have")
    for i, s in enumerate(p.summaries):
        if not all(np.isfinite(x).all() for x in (s.K, s.normals, s.offsets, s.weights)):
            raise ValueError(f"frame {i} has non-finite planes")
    if p.frame_planes and len(p.frame_planes) != n:
        raise ValueError(f"{len(p.frame_planes)} frame planes for {n} frames")


def read_predictions(path: str | Path) -> SequencePredictions:
    """Read a predictions file written by :func:`write_predictions`; ``InputError`` naming the file when it is
    missing, not an npz, another format or version, or inconsistent."""
    path = Path(path)
    hint = "give a .npz written by seqplanes reconstruct --save-predictions"
    refuse_special_file(path, "predictions file")
    if not path.exists():
        raise InputError(f"predictions file {path} does not exist; {hint}")
    if path.is_dir():
        raise InputError(f"predictions file {path} is a folder; {hint}")
    try:
        z = np.load(path, allow_pickle=False)
    except PermissionError:
        raise InputError(f"predictions file {path} cannot be read (permission denied); {hint}") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):  # numpy's own words suggest unpickling: not ours
        raise InputError(f"{path} is not a predictions file (not an .npz archive); {hint}") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise InputError(f"{path} is a single .npy array, not a predictions file; {hint}")
    with z:
        try:
            meta = json.loads(str(z["meta"][()]))
            found = meta.get("format") if isinstance(meta, dict) else None
        except (KeyError, ValueError, TypeError, zipfile.BadZipFile):
            found = None
        if found != FORMAT:
            what = f"format {found!r}" if isinstance(found, str) else "no seqplanes predictions format"
            raise InputError(f"{path} has {what}, this version reads {FORMAT!r}; {hint}")
        try:
            names = tuple(str(v) for v in meta["names"])
            pairs, hits = _pairs(z, list(meta["evidence"]))
            # the bundle adjustment's track pairs (files written before them have none)
            track_pairs = _pairs({k.removeprefix("track_"): z[k] for k in z.files if k.startswith("track_")},
                                 list(meta["track_evidence"]))[0] if "track_evidence" in meta else ()
            gt = z["gt_world_from_cam"] if "gt_world_from_cam" in z else None
            predictions = SequencePredictions(
                K=z["K"].reshape(3, 3), width=int(meta["width"]), height=int(meta["height"]), names=names,
                summaries=_summaries(z, len(names)), pairs=pairs, hits=hits, frame_planes=_frame_planes(z),
                gt_world_from_cam=gt, intrinsics_source=str(meta["intrinsics_source"]),
                predictor=str(meta["predictor"]), verified=bool(meta["verified"]), options=dict(meta["options"]),
                timings={str(k): float(v) for k, v in dict(meta["timings"]).items()}, track_pairs=track_pairs,
            )
            if not names:
                raise ValueError("no frames")
            _check(predictions)
        except (KeyError, ValueError, TypeError, IndexError, zipfile.BadZipFile, ShapelyError) as e:
            raise InputError(f"{path} is a damaged or inconsistent predictions file ({type(e).__name__}: {e}); "
                             f"{hint}") from None
    return predictions
