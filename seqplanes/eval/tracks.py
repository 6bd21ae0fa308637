"""Plane tracks scored against ground-truth plane ids: each predicted plane's ground-truth id by mask IoU, and the
purity and completeness of the tracks (tests and ``benchmarks/bench_pipeline.py``)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from seqplanes.eval.metrics import mask_iou
from seqplanes.types import PlaneTrack


def gt_ids_by_iou(segmentation: np.ndarray, num_planes: int, gt_id_map: np.ndarray, min_iou: float = 0.5) -> np.ndarray:
    """Ground-truth id ``[P]`` of each predicted plane: the GT plane of best mask IoU if it is >= ``min_iou``,
    else 0. The GT map is resampled (nearest) to the segmentation's size when they differ."""
    seg = np.asarray(segmentation)
    gt = np.asarray(gt_id_map)
    h, w = seg.shape
    if gt.shape != (h, w):
        rows = np.minimum(((np.arange(h) + 0.5) * gt.shape[0] / h).astype(np.int64), gt.shape[0] - 1)
        cols = np.minimum(((np.arange(w) + 0.5) * gt.shape[1] / w).astype(np.int64), gt.shape[1] - 1)
        gt = gt[rows][:, cols]
    ids = np.unique(gt[gt > 0])
    if num_planes == 0 or len(ids) == 0:
        return np.zeros(num_planes, dtype=np.int64)
    lut = np.full(int(gt.max()) + 1, -1, dtype=np.int64)
    lut[ids] = np.arange(len(ids))
    seg = np.where((seg >= 0) & (seg < num_planes), seg, -1)
    iou = mask_iou(seg, num_planes, lut[gt], len(ids))  # [P, M]
    best = iou.argmax(1)
    return np.where(iou[np.arange(num_planes), best] >= min_iou, ids[best], 0).astype(np.int64)


def track_scores(tracks: Sequence[PlaneTrack] | Sequence[Sequence[tuple[int, int]]],
                 gt_ids: Sequence[np.ndarray]) -> dict:
    """Purity and completeness of plane tracks against ground-truth plane ids.

    Args:
        tracks: :class:`PlaneTrack` s (or bare observation lists ``[(frame, k), ...]``).
        gt_ids: per frame, ``[P_i]`` GT id of each plane (0 = no GT plane; such observations are ignored).

    Returns:
        ``{"purity", "completeness", "num_tracks", "num_tracks_multi", "num_gt_planes"}``: purity = share of
        observations that carry their track's majority GT id; completeness = share of the observations of each
        GT id that lie in that id's largest track (both observation-weighted, 1.0 when tracks equal GT ids).
    """
    obs_lists = [t.observations if isinstance(t, PlaneTrack) else t for t in tracks]
    pure = total = 0
    best_in_track: dict[int, int] = {}
    per_gt: dict[int, int] = {}
    for obs in obs_lists:
        ids = [int(gt_ids[f][k]) for f, k in obs]
        ids = [i for i in ids if i > 0]
        if not ids:
            continue
        vals, counts = np.unique(ids, return_counts=True)
        pure += int(counts.max())
        total += len(ids)
        for v, c in zip(vals, counts):
            best_in_track[int(v)] = max(best_in_track.get(int(v), 0), int(c))
            per_gt[int(v)] = per_gt.get(int(v), 0) + int(c)
    complete = sum(best_in_track.values())
    return {
        "purity": pure / total if total else float("nan"),
        "completeness": complete / sum(per_gt.values()) if per_gt else float("nan"),
        "num_tracks": len(obs_lists),
        "num_tracks_multi": sum(1 for o in obs_lists if len(o) >= 2),
        "num_gt_planes": len(per_gt),
    }
