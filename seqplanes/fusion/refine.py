"""Per-pair pose refinement from matched planes: closed-form rotation (normals, Kabsch) and translation (offsets).

Robust over the matches (hypotheses from triples, truncated residual), and only accepted when it lowers the
plane residual of the regressed pose. Not in the paper; measured in tests/test_fusion_refine.py.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from seqplanes import geometry, validate
from seqplanes.types import FramePlanes, FrameSummary, PairPrediction


@dataclass(frozen=True)
class RefineOptions:
    """Per-pair plane-based refinement of the pairs whose pose is the network's (:func:`refine_pair_pose`)."""

    enabled: bool = False  # off by default (``reconstruct --refine``)
    sigma_angle_deg: float = 2.0
    sigma_offset_m: float = 0.05

    def __post_init__(self):
        validate.flag(self.enabled, "refine option enabled")
        for name in ("sigma_angle_deg", "sigma_offset_m"):
            validate.number(getattr(self, name), f"refine option {name}", low=0, low_open=True)


@dataclass(frozen=True)
class RefineResult:
    """Outcome of :func:`refine_pair_pose` for one pair."""

    cam_a_from_cam_b: np.ndarray  # [4, 4] refined pose if accepted, else the regressed one
    accepted: bool
    residual_before: float  # plane residual of the regressed pose (see plane_residual)
    residual_after: float  # of the refined candidate (inf when there was none)
    num_inliers: int
    reason: str  # "accepted", "few matches", "degenerate normals", "no improvement", "fragile and far"


def plane_residuals(
    cam_a_from_cam_b: np.ndarray, n_a: np.ndarray, d_a: np.ndarray, n_b: np.ndarray, d_b: np.ndarray, *,
    sigma_angle_deg: float = 2.0, sigma_offset: float = 0.05,
) -> np.ndarray:
    """Squared, sigma-normalised disagreement ``[M]`` of matched planes after moving b's planes into a.

    ``(angle(R n_b, n_a) / sigma_angle)^2 + ((d_b + R n_b . t - d_a) / sigma_offset)^2``; orientation is kept,
    so a plane seen from opposite sides counts as a large residual.
    """
    n_ab, d_ab = geometry.transform_plane_oriented(cam_a_from_cam_b, n_b, d_b)
    ang = np.arccos(np.clip(np.einsum("mi,mi->m", n_ab, n_a), -1.0, 1.0))
    return (ang / np.radians(sigma_angle_deg)) ** 2 + ((d_ab - d_a) / sigma_offset) ** 2


def _truncated_cost(r2: np.ndarray, w: np.ndarray, cap: float) -> float:
    return float(w @ np.minimum(r2, cap) / max(w.sum(), 1e-12))


def _fit(n_a, d_a, n_b, d_b, w) -> np.ndarray:
    """Weighted closed-form pose: R from the normals (Kabsch), t from the offsets (least squares)."""
    R = geometry.kabsch_rotation(n_b, n_a, w)
    n = n_a + n_b @ R.T  # both estimates of the normal in frame a; their mean halves the normal noise
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    sw = np.sqrt(w)
    t, *_ = np.linalg.lstsq(n * sw[:, None], (d_a - d_b) * sw, rcond=None)
    return geometry.make_pose(R, t)


def normal_spread(normals: np.ndarray, weights: np.ndarray) -> float:
    """Smallest eigenvalue of the weighted second moment of unit normals ``[M, 3]``: 0 when they lie in a
    plane (translation undetermined along its normal), 1/3 at best (three orthogonal directions)."""
    w = weights / max(weights.sum(), 1e-12)
    return float(np.linalg.eigvalsh((normals * w[:, None]).T @ normals)[0])


def refine_pair_pose(
    pair: PairPrediction, planes_a: FramePlanes | FrameSummary, planes_b: FramePlanes | FrameSummary, *,
    min_matches: int = 3, min_spread: float = 0.02, sigma_angle_deg: float = 2.0,
    sigma_offset: float = 0.05, cap: float = 9.0,
    max_hypotheses: int = 200, max_change_m: float = 0.3, max_change_deg: float = 10.0, seed: int = 0,
) -> RefineResult:
    """Plane-based refinement of ``pair.cam_a_from_cam_b`` from the planes (normals, offsets, areas) of its frames.

    Hypotheses are fitted to every triple of matches (or ``max_hypotheses`` random ones) whose normals span
    3D, plus the regressed pose itself; each is scored by the truncated mean residual (:func:`plane_residuals`
    capped at ``cap``, weights = smaller area of the two planes). The best one's inliers (residual below
    ``cap``) are refit twice. The refit is accepted when its inlier normals have spread >= ``min_spread``
    (:func:`normal_spread`) and its truncated residual over all matches is lower than the regressed pose's;
    a fit that would lose that spread without any one of its inliers (so one wrong match could have made it)
    is further held within ``max_change_m`` / ``max_change_deg`` of the regressed pose.
    """
    T0 = np.asarray(pair.cam_a_from_cam_b, dtype=np.float64)
    m = np.asarray(pair.matches, dtype=np.int64).reshape(-1, 2)
    n_a, d_a = planes_a.normals[m[:, 0]].astype(np.float64), planes_a.offsets[m[:, 0]].astype(np.float64)
    n_b, d_b = planes_b.normals[m[:, 1]].astype(np.float64), planes_b.offsets[m[:, 1]].astype(np.float64)
    w = np.minimum(planes_a.areas[m[:, 0]], planes_b.areas[m[:, 1]]).astype(np.float64) + 1.0

    def cost(T):
        return _truncated_cost(plane_residuals(T, n_a, d_a, n_b, d_b, sigma_angle_deg=sigma_angle_deg,
                                               sigma_offset=sigma_offset), w, cap)

    before = cost(T0)
    if len(m) < min_matches:
        return RefineResult(T0, False, before, float("inf"), 0, "few matches")

    triples = list(itertools.combinations(range(len(m)), 3))
    if len(triples) > max_hypotheses:
        rng = np.random.default_rng(seed)
        triples = [triples[i] for i in rng.choice(len(triples), max_hypotheses, replace=False)]
    hypotheses = [T0]
    for tri in triples:
        idx = list(tri)
        # |det| of the three normals: how well they fix all three translation directions
        if abs(np.linalg.det(n_a[idx])) < 0.1 or abs(np.linalg.det(n_b[idx])) < 0.1:
            continue
        hypotheses.append(_fit(n_a[idx], d_a[idx], n_b[idx], d_b[idx], w[idx]))
    best = min(hypotheses, key=cost)

    inl = np.zeros(len(m), dtype=bool)
    for _ in range(2):
        r2 = plane_residuals(best, n_a, d_a, n_b, d_b, sigma_angle_deg=sigma_angle_deg, sigma_offset=sigma_offset)
        inl = r2 < cap
        if inl.sum() < 3 or normal_spread(n_a[inl], w[inl]) < min_spread:
            return RefineResult(T0, False, before, float("inf"), int(inl.sum()), "degenerate normals")
        best = _fit(n_a[inl], d_a[inl], n_b[inl], d_b[inl], w[inl])
    after = cost(best)
    if not after < before - 1e-9:  # round-off must not count as an improvement of an exact pose
        return RefineResult(T0, False, before, after, int(inl.sum()), "no improvement")
    # A fit that loses its spread without one of its inliers rests on that single match in some direction;
    # a wrong match there cannot be told from a right one, so such a fit may only move the pose a little.
    idx = np.flatnonzero(inl)
    fragile = any(normal_spread(n_a[np.delete(idx, j)], w[np.delete(idx, j)]) < min_spread for j in range(len(idx)))
    if fragile:
        dt, dr = geometry.pose_errors(best, T0)
        if dt > max_change_m or dr > max_change_deg:
            return RefineResult(T0, False, before, after, int(inl.sum()), "fragile and far")
    return RefineResult(best, True, before, after, int(inl.sum()), "accepted")
