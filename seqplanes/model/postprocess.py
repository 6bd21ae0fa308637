"""Raw network outputs -> ``FramePlanes`` (single-view inference, paper sec. 3.3) and ``PairPrediction``
(hard plane matches from the correspondence matrix plus the geometric filter, paper sec. 4.3)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from seqplanes import geometry
from seqplanes.types import FramePlanes, PairPrediction

NON_PLANE, PLANE, NO_OBJECT = 0, 1, 2
MASK_PROB_FLOOR = 0.001  # a pixel no kept plane mask reaches this probability is non-plane (authors' value)


def frame_planes(enc: dict, index: int, image_size: tuple[int, int], K: np.ndarray | None = None,
                 mask_floor: float = MASK_PROB_FLOOR) -> FramePlanes:
    """Planes of image ``index`` of a batch encoding (``Network.encode`` output).

    * kept queries: those whose argmax class is *plane*; if there are none, the query with the highest plane
      probability (so every frame yields at least a candidate);
    * segmentation at ``image_size = (W, H)`` (the network input's size): the kept masks and the masks of
      *non-plane*-classified queries are bilinearly upsampled and take a per-pixel argmax; a pixel is
      non-plane (-1) where a non-plane query wins or where every kept mask probability is below
      ``mask_floor``. No-object queries take no part;
    * kept planes that win no pixel are dropped (they cannot be matched, merged or drawn), so plane index
      ``k`` runs over planes with ``areas > 0`` (possibly none);
    * ``normals, offsets`` from ``p`` (``d = 1 / |p|``), depth = planar depth of each pixel's plane from
      ``p`` and ``K`` (0 on non-plane pixels and where the ray misses the plane), scores = plane probability.

    ``K`` is the 3x3 intrinsics at ``image_size``; default ``enc["K"][index]``.
    """
    W, H = int(image_size[0]), int(image_size[1])
    logits = enc["logits"][index].detach().float()
    if K is None:
        K = enc["K"][index].detach().cpu().double().numpy()
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    probs = logits.softmax(-1)
    label = probs.argmax(-1)
    kept = torch.nonzero(label == PLANE).flatten()
    if kept.numel() == 0:
        kept = probs[:, PLANE].argmax().reshape(1)
    non_plane = torch.nonzero(label == NON_PLANE).flatten()
    non_plane = non_plane[~torch.isin(non_plane, kept)]

    masks = enc["mask_logits"][index].detach().float()[torch.cat([kept, non_plane])]
    masks = F.interpolate(masks[None], size=(H, W), mode="bilinear", align_corners=False)[0].sigmoid()
    P0 = kept.numel()
    winner = masks.argmax(0)
    planar = (winner < P0) & (masks[:P0].max(0).values >= mask_floor)
    seg = torch.where(planar, winner, torch.full_like(winner, -1)).cpu().numpy().astype(np.int64)

    # drop kept planes without pixels and renumber k = 0 .. P-1
    areas = np.bincount(seg[seg >= 0], minlength=P0)[:P0]
    keep = np.flatnonzero(areas > 0)
    remap = np.full(P0 + 1, -1, dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    seg = remap[seg].astype(np.int32)  # -1 indexes the last entry, which stays -1

    query_index = kept.cpu().numpy()[keep].astype(np.int64)
    params = enc["params"][index].detach().double().cpu().numpy()[query_index]
    normals, offsets = geometry.param_to_plane(params)
    depth = np.zeros((H, W), dtype=np.float32)
    if len(keep):
        per_plane = geometry.planar_depth(params, K, H, W)  # [P, H, W]
        rows, cols = np.nonzero(seg >= 0)
        depth[rows, cols] = per_plane[seg[rows, cols], rows, cols]
    scores = probs[:, PLANE].cpu().numpy().astype(np.float64)[query_index]
    return FramePlanes(
        segmentation=seg, normals=normals.reshape(-1, 3), offsets=offsets.reshape(-1), scores=scores, depth=depth,
        K=K, query_index=query_index, areas=areas[keep].astype(np.int64),
    )


def mutual_nearest_matches(corr: np.ndarray, allowed_a: np.ndarray, allowed_b: np.ndarray,
                           theta: float) -> tuple[np.ndarray, np.ndarray]:
    """Hard matches ``[M, 2]`` (row, column) and their values ``[M]`` from a correspondence matrix
    ``corr [N_a, N_b]`` (the authors' rule, written out):

    1. threshold ``tau = theta * min(max_m sum_n C[m, n], max_n sum_m C[m, n])``, computed on the full ``C``:
       the larger of the row-sum maxima and column-sum maxima is capped by the smaller so the threshold is
       relative to how much mass C puts on its best-supported row/column (``tau = theta`` for a confident
       permutation, whose row and column sums are 1);
    2. rows not in ``allowed_a`` and columns not in ``allowed_b`` are zeroed (plane queries only);
    3. a pair (m, n) is kept iff n = argmax of row m, m = argmax of column n, and ``C[m, n] > tau``.
    """
    C = np.asarray(corr, dtype=np.float64)
    if C.ndim != 2:
        raise ValueError(f"corr must be [N_a, N_b], got {C.shape}")
    tau = theta * min(C.sum(axis=1).max(initial=0.0), C.sum(axis=0).max(initial=0.0))
    masked = np.zeros_like(C)
    rows, cols = np.asarray(allowed_a, dtype=np.int64), np.asarray(allowed_b, dtype=np.int64)
    masked[np.ix_(rows, cols)] = C[np.ix_(rows, cols)]
    if masked.size == 0 or not masked.any():
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    best_col = masked.argmax(axis=1)
    best_row = masked.argmax(axis=0)
    m = np.arange(C.shape[0])
    mutual = best_row[best_col] == m
    values = masked[m, best_col]
    ok = mutual & (values > tau)
    matches = np.stack([m[ok], best_col[ok]], axis=1).astype(np.int64)
    return matches, values[ok]


def consistent_matches(matches: np.ndarray, planes_a: FramePlanes, planes_b: FramePlanes,
                       cam_a_from_cam_b: np.ndarray, max_normal_deg: float, max_offset_m: float) -> np.ndarray:
    """Boolean mask ``[M]`` over plane matches ``(k_a, k_b)``: plane b moved into camera a by the pose must
    agree with plane a within ``max_normal_deg`` (angle of the normals) and ``max_offset_m`` (|d_a - d_b'|)."""
    if len(matches) == 0:
        return np.zeros(0, dtype=bool)
    n_b, d_b = geometry.transform_plane(cam_a_from_cam_b, planes_b.normals[matches[:, 1]],
                                        planes_b.offsets[matches[:, 1]])
    n_a, d_a = planes_a.normals[matches[:, 0]], planes_a.offsets[matches[:, 0]]
    cos = np.clip(np.sum(n_a * n_b, axis=1), -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))
    return (angle <= max_normal_deg) & (np.abs(d_a - d_b) <= max_offset_m)


def pair_prediction(pair_out: dict, planes_a: FramePlanes, planes_b: FramePlanes, a: int, b: int,
                    theta: float = 0.17, max_normal_deg: float = 45.0, max_offset_m: float = 1.0,
                    index: int = 0) -> PairPrediction:
    """``PairPrediction`` for frames ``a`` then ``b`` from ``Network.pair`` output (batch element ``index``)
    and the two frames' ``FramePlanes``.

    Matches come from :func:`mutual_nearest_matches` over C restricted to the kept queries of each frame
    (``FramePlanes.query_index``: plane-classified queries, or the fallback best one), are translated to
    plane indices k, and filtered by :func:`consistent_matches` with the predicted pose. theta = 0.17 is the
    paper's ScanNetv2 value (0.08 for Matterport3D); 45 deg / 1 m are the filter limits.
    """
    corr = pair_out["corr"][index].detach().double().cpu().numpy()
    T = pair_out["cam_a_from_cam_b"][index].detach().double().cpu().numpy()
    q_matches, values = mutual_nearest_matches(corr, planes_a.query_index, planes_b.query_index, theta)
    k_of_a = {int(q): k for k, q in enumerate(planes_a.query_index)}
    k_of_b = {int(q): k for k, q in enumerate(planes_b.query_index)}
    matches = np.array([[k_of_a[int(i)], k_of_b[int(j)]] for i, j in q_matches], dtype=np.int64).reshape(-1, 2)
    ok = consistent_matches(matches, planes_a, planes_b, T, max_normal_deg, max_offset_m)
    return PairPrediction(a=int(a), b=int(b), cam_a_from_cam_b=T, matches=matches[ok],
                          match_scores=np.clip(values[ok], 0.0, 1.0))
