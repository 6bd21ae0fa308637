"""Planes fitted to triangulated keypoints, and plane correspondences voted by keypoint matches.

The network's plane offsets are its weakest output (half a metre off on held-out pairs), while a keypoint match
seen by two posed cameras is a 3D point. Here, with the chosen poses:

- every verified pair's inlier matches are looked up in both frames' plane segmentations (:func:`plane_hits`);
  a match whose ends lie in plane ``p`` of frame a and plane ``q`` of frame b votes for ``p <-> q``
  (:func:`vote_matches`), beside the network's correspondences (:func:`with_keypoint_matches`);
- the matches are triangulated in metric camera coordinates and collected per frame and plane
  (:func:`frame_points`);
- each frame plane with at least ``min_points`` points gets its offset from them (the median of ``n . X`` along the
  network's normal: :func:`refit_frame_offsets`); each fused track with points from its observations gets its
  world plane from all of them, the normal too where the points span an area (:func:`refit_track_planes`).
  The network's parameters stay the prior: planes without points keep them, and a point fit that would turn a
  normal by more than ``max_normal_change_deg`` is refused.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from seqplanes import geometry as g
from seqplanes import validate
from seqplanes.features.verify import triangulate
from seqplanes.types import FramePlanes, FrameSummary, PairPrediction, PlaneHits, TrackPlane


@dataclass(frozen=True)
class PointPlaneOptions:
    """What the verified pairs' keypoint matches do to the planes (this module; only with keypoint verification).

    Votes for plane correspondences are on; planes refit to triangulated keypoints is opt-in: on synthetic video it
    helped where the keypoint poses were right and hurt where they were not, and lost on average (scene depth,
    docs/architecture.md)."""

    plane_votes: bool = True  # keypoint matches vote for plane correspondences (:func:`with_keypoint_matches`)
    planes_from_points: bool = False  # frame and track planes refit to triangulated keypoints

    def __post_init__(self):
        validate.flag(self.plane_votes, "point-plane option plane_votes")
        validate.flag(self.planes_from_points, "point-plane option planes_from_points")


@dataclass(frozen=True)
class PlanePoints:
    """Triangulated keypoints of one frame in its camera frame, with the plane each falls in."""

    k: np.ndarray  # [N] int plane index of the frame
    X: np.ndarray  # [N, 3] float64 camera-frame points (metres)


def _lookup(planes: FramePlanes, xy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    seg = np.asarray(planes.segmentation)
    h, w = seg.shape
    u = np.floor(xy[:, 0] * w / size[0]).astype(np.int64)
    v = np.floor(xy[:, 1] * h / size[1]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    k = np.full(len(xy), -1, np.int64)
    k[inside] = seg[v[inside], u[inside]]
    return k


def plane_hits(pair: PairPrediction, planes_a: FramePlanes, planes_b: FramePlanes, image_size: tuple[int, int]
               ) -> PlaneHits | None:
    """The plane hits of a verified pair's inliers (``None`` when the pair has no keypoint evidence)."""
    ev = pair.evidence
    if ev is None or ev.inliers is None or len(ev.inliers) == 0:
        return None
    m = ev.inliers
    return PlaneHits(pair.a, pair.b, m, _lookup(planes_a, m.xy_a, image_size), _lookup(planes_b, m.xy_b, image_size))


def vote_matches(hits: PlaneHits, min_votes: int = 5, min_share: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """``(matches [m, 2] (k_a, k_b), scores [m])``: plane pairs that keypoint matches vote for, one-to-one.

    ``p <-> q`` is kept when at least ``min_votes`` matches join them and they are at least ``min_share`` of the
    matches of ``p`` that land on a plane in b and of those of ``q`` that land on a plane in a; its score is the
    smaller of the two shares.
    """
    both = (hits.k_a >= 0) & (hits.k_b >= 0)
    if not both.any():
        return np.zeros((0, 2), np.int64), np.zeros(0)
    pq, votes = np.unique(np.column_stack([hits.k_a[both], hits.k_b[both]]), axis=0, return_counts=True)
    per_a = {k: c for k, c in zip(*np.unique(hits.k_a[both], return_counts=True))}
    per_b = {k: c for k, c in zip(*np.unique(hits.k_b[both], return_counts=True))}
    out, scores = [], []
    for (p, q), v in zip(pq.tolist(), votes.tolist()):
        share = min(v / per_a[p], v / per_b[q])
        if v >= min_votes and share >= min_share:
            out.append((p, q))
            scores.append(share)
    if not out:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    return np.array(out, np.int64), np.array(scores)


def with_keypoint_matches(pair: PairPrediction, hits: PlaneHits | None, min_votes: int = 5) -> PairPrediction:
    """The pair's plane matches with the keypoint-voted ones first (``match_voted``, so they join tracks before any
    network match; their score is the vote share), then the network's matches that touch neither of their planes."""
    if hits is None:
        return pair
    kp, share = vote_matches(hits, min_votes)
    if not len(kp):
        return pair
    used_a, used_b = set(kp[:, 0].tolist()), set(kp[:, 1].tolist())
    net = np.asarray(pair.matches, np.int64).reshape(-1, 2)
    keep = np.array([a not in used_a and b not in used_b for a, b in net.tolist()], bool)
    matches = np.concatenate([kp, net[keep]]) if keep.any() else kp
    scores = np.concatenate([share, np.asarray(pair.match_scores, np.float64)[keep]]) if keep.any() else share
    voted = np.arange(len(matches)) < len(kp)
    return replace(pair, matches=matches, match_scores=scores, match_voted=voted)


def frame_points(pairs: Sequence[PairPrediction], hits: dict[tuple[int, int], PlaneHits], K: np.ndarray,
                 num_frames: int, *, min_angle_deg: float = 2.0) -> list[PlanePoints]:
    """Every frame's triangulated keypoints on its planes, from all pairs with hits (their final relative poses)."""
    ks: list[list[np.ndarray]] = [[] for _ in range(num_frames)]
    Xs: list[list[np.ndarray]] = [[] for _ in range(num_frames)]
    for p in pairs:
        h = hits.get((p.a, p.b))
        if h is None:
            continue
        T = np.asarray(p.cam_a_from_cam_b, np.float64)
        X_a, angle = triangulate(h.matches, K, K, T)
        ok = (angle >= min_angle_deg) & np.isfinite(X_a).all(1)
        X_b = (X_a - T[:3, 3]) @ T[:3, :3]
        for f, k, X in ((p.a, h.k_a, X_a), (p.b, h.k_b, X_b)):
            sel = ok & (k >= 0)
            ks[f].append(k[sel])
            Xs[f].append(X[sel])
    return [PlanePoints(np.concatenate(k) if k else np.zeros(0, np.int64),
                        np.concatenate(X) if X else np.zeros((0, 3))) for k, X in zip(ks, Xs)]


def _robust_offset(n: np.ndarray, X: np.ndarray, max_residual: float) -> tuple[float, np.ndarray]:
    d = X @ n
    med = float(np.median(d))
    inl = np.abs(d - med) <= max_residual
    return (float(np.median(d[inl])) if inl.any() else med), inl


def refit_frame_offsets(summaries: Sequence[FrameSummary], points: Sequence[PlanePoints], min_points: int = 3,
                        max_offset_change: float = 1.5) -> tuple[list[FrameSummary], int]:
    """Frame planes' offsets from their points along the network's normals; ``(summaries, planes refit)``.

    A refit that would move an offset by more than ``max_offset_change`` metres (or make it non-positive) is
    refused: such points belong to something in front of the plane that the segmentation included.
    """
    out, refit = [], 0
    for s, pts in zip(summaries, points):
        offsets = np.array(s.offsets, dtype=np.float64)
        changed = 0
        for k in np.unique(pts.k):
            sel = pts.k == k
            if sel.sum() < min_points or k >= len(offsets):
                continue
            d, _ = _robust_offset(s.normals[k], pts.X[sel], max_residual=0.1 * max(offsets[k], 0.5))
            if d > 0 and abs(d - offsets[k]) <= max_offset_change:
                offsets[k] = d
                changed += 1
        out.append(replace(s, offsets=offsets) if changed else s)
        refit += changed
    return out, refit


def refit_track_planes(merged: Sequence[TrackPlane], points: Sequence[PlanePoints], world_from_cam: np.ndarray, *,
                       min_points: int = 3, min_normal_points: int = 12, min_spread_m: float = 0.3,
                       max_normal_change_deg: float = 20.0, max_offset_change: float = 1.5
                       ) -> tuple[list[TrackPlane], dict]:
    """Track world planes from the points of all their observations: ``(merged tracks, statistics)``.

    Tracks with ``min_points`` points get the
    offset along their normal; with ``min_normal_points`` spanning ``min_spread_m`` in both in-plane directions,
    the normal too (least squares on the inliers of the offset fit, kept only within ``max_normal_change_deg``).
    """
    out, n_offset, n_normal = [], 0, 0
    for track in merged:
        n, d = track.normal, track.offset
        Xw = []
        for f, k in track.observations:
            pts = points[f]
            sel = pts.k == k
            if sel.any():
                Xw.append(g.transform_points(world_from_cam[f], pts.X[sel]))
        if not Xw or sum(len(x) for x in Xw) < min_points:
            out.append(track)
            continue
        X = np.concatenate(Xw)
        n = np.asarray(n, np.float64)
        d_new, inl = _robust_offset(n, X, max_residual=0.1)
        if abs(d_new - d) > max_offset_change:
            out.append(track)
            continue
        n_offset += 1
        if inl.sum() >= min_normal_points:
            P = X[inl]
            c = P.mean(0)
            _, sv, Vt = np.linalg.svd(P - c, full_matrices=False)
            spread = sv[:2] / np.sqrt(len(P))
            n_fit = Vt[2] * np.sign(Vt[2] @ n or 1.0)
            if spread[1] >= min_spread_m / np.sqrt(12) and np.degrees(np.arccos(np.clip(n_fit @ n, -1, 1))) \
                    <= max_normal_change_deg:
                n, d_new = n_fit, float(c @ n_fit)
                n_normal += 1
        out.append(TrackPlane(track.observations, n, d_new))
    return out, {"offset_refit": n_offset, "normal_refit": n_normal}
