"""One scale along the sequence: the translations of keypoint-posed pairs made consistent with each other.

Each keypoint pose's metric scale comes from the network's planar depth (``features/verify.py``), which is noisy frame
by frame (tens of percent on real frames), so chained poses would wobble in scale. Two pairs that share a frame (the
consecutive ``(i - 1, i)`` and ``(i, i + 1)``, or a bridge ``(i - 2, i)`` and its neighbours) see the same keypoints
of that frame: their triangulated depths there fix the ratio of the two translations to about a percent. One linear
least squares in log-scale then combines those ratios (tight) with every pair's own network scale (loose prior), as
monocular visual odometry does with a metric prior: the shape of the trajectory comes from the keypoints, its metres
from the network.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from seqplanes.features.verify import KEYPOINT_TRANSLATION_SOURCES, triangulate
from seqplanes.types import MatchedPixels, PairPrediction


@dataclass(frozen=True)
class ScaleReport:
    """What :func:`consistent_scales` did: pairs rescaled, links between them, and the factors applied."""

    pairs: int  # keypoint-posed pairs whose scale was solved
    links: int  # pairs of them tied by shared keypoints of a common frame
    factors: tuple[float, ...]  # multiplier applied to each solved pair's translation, in pair order


def _depths(inliers: MatchedPixels, K: np.ndarray, cam_a_from_cam_b: np.ndarray, min_angle_deg: float):
    """Depths of the inlier matches in both cameras: ``({xy_a: z_a}, {xy_b: z_b})`` of well-triangulated points."""
    X, angle = triangulate(inliers, K, K, cam_a_from_cam_b)
    T = np.asarray(cam_a_from_cam_b, np.float64)
    X_b = (X - T[:3, 3]) @ T[:3, :3]  # X_b = R^T (X_a - t)
    ok = (angle >= min_angle_deg) & np.isfinite(X[:, 2]) & (X[:, 2] > 0) & (X_b[:, 2] > 0)
    za = {tuple(p): z for p, z in zip(inliers.xy_a[ok], X[ok, 2])}
    zb = {tuple(p): z for p, z in zip(inliers.xy_b[ok], X_b[ok, 2])}
    return za, zb


def _log_depth_ratio(zp: dict, zq: dict, min_points: int) -> tuple[float, float] | None:
    """``(median log(zp / zq), its robust standard error)`` over the keypoints both depth maps have, or None with
    fewer than ``min_points`` of them."""
    common = zp.keys() & zq.keys()
    if len(common) < min_points:
        return None
    logs = np.log([zp[c] / zq[c] for c in common])
    med = float(np.median(logs))
    return med, max(1.4826 * float(np.median(np.abs(logs - med))) / np.sqrt(len(logs)), 0.005)


def consistent_scales(pairs: Sequence[PairPrediction], K: np.ndarray, *, min_points: int = 8,
                      min_angle_deg: float = 0.25, sigma_prior: float = 0.3) -> tuple[list[PairPrediction],
                                                                                          ScaleReport]:
    """Rescale the translations of the keypoint-posed pairs (``evidence.source == "keypoints"``, any frame offset).

    Unknowns ``x_k = log`` of pair ``k``'s scale factor. Residuals: ``x_k / sigma_prior`` (the network's scale of
    that pair, loose) and, for two pairs sharing a frame and at least ``min_points`` well-triangulated keypoints of
    it, ``(x_q - x_p - log rho) / sigma`` with ``rho`` the median ratio of pair ``p``'s depth estimates to pair
    ``q``'s and ``sigma`` its robust standard error. A rescaled pair's ``scale_source`` becomes ``"chain"``; a
    keypoint-posed pair tied to no other (no shared frame, or too few shared points) and every other pair are
    returned unchanged, with the scale source they had.
    """
    K = np.asarray(K, np.float64)
    order = sorted(range(len(pairs)), key=lambda i: (pairs[i].a, pairs[i].b))
    solved = [i for i in order if pairs[i].evidence is not None
              and pairs[i].evidence.source in KEYPOINT_TRANSLATION_SOURCES and pairs[i].evidence.inliers is not None
              and np.linalg.norm(np.asarray(pairs[i].cam_a_from_cam_b)[:3, 3]) > 0]
    if not solved:
        return list(pairs), ScaleReport(0, 0, ())
    # depths[k][frame]: {xy: depth} of pair k's well-triangulated inliers in that frame
    depths = []
    for i in solved:
        za, zb = _depths(pairs[i].evidence.inliers, K, pairs[i].cam_a_from_cam_b, min_angle_deg)
        depths.append({pairs[i].a: za, pairs[i].b: zb})
    n = len(solved)
    rows, rhs = [], []
    for k in range(n):
        r = np.zeros(n)
        r[k] = 1.0 / sigma_prior
        rows.append(r)
        rhs.append(0.0)
    by_frame: dict[int, list[int]] = {}
    for k, i in enumerate(solved):
        by_frame.setdefault(pairs[i].a, []).append(k)
        by_frame.setdefault(pairs[i].b, []).append(k)
    links = 0
    linked = np.zeros(n, dtype=bool)  # pairs tied to another by shared keypoints: the chain scales them
    for frame, ks in sorted(by_frame.items()):
        for p, q in itertools.combinations(ks, 2):
            ratio = _log_depth_ratio(depths[p][frame], depths[q][frame], min_points)
            if ratio is None:
                continue
            med, sigma = ratio
            r = np.zeros(n)
            r[q], r[p] = 1.0 / sigma, -1.0 / sigma
            rows.append(r)
            rhs.append(med / sigma)
            links += 1
            linked[[p, q]] = True
    x = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    # a pair with no link has its prior alone (x = 0): it keeps its own scale, and the source that gave it
    factors = np.where(linked, np.exp(x), 1.0)
    out = list(pairs)
    for k, i in enumerate(solved):
        if not linked[k]:
            continue
        p = pairs[i]
        T = np.array(p.cam_a_from_cam_b, dtype=np.float64)
        T[:3, 3] *= factors[k]
        ev = replace(p.evidence, scale_m=float(np.linalg.norm(T[:3, 3])), scale_source="chain")
        out[i] = replace(p, cam_a_from_cam_b=T, evidence=ev)
    return out, ScaleReport(n, links, tuple(float(f) for f in factors))
