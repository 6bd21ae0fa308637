"""Track planes: the robust merge of a track's observations into one world plane (observations that disagree leave
the track), and the re-association of tracks of one plane that the pair matches left apart.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.affinity

from seqplanes import geometry, validate
from seqplanes.fusion.extents import track_outline
from seqplanes.fusion.tracks import FrameDisjointUnionFind
from seqplanes.types import FrameSummary, Observation, TrackPlane


@dataclass(frozen=True)
class MergeOptions:
    """Track planes (:func:`merge_track_planes`) and re-association (:func:`reassociate_tracks`)."""

    # an observation within both limits of the consensus is an inlier
    max_angle_deg: float = 20.0
    max_offset_m: float = 0.3
    split_outliers: bool = True  # rejected observations leave the track and form their own
    # joining tracks of one plane that the matches left apart (same world plane, overlapping extents)
    reassociate: bool = True
    reassociate_max_angle_deg: float = 10.0
    reassociate_max_offset_m: float = 0.15
    reassociate_min_overlap: float = 0.5  # share of the smaller extent
    # a plane only one frame has, where a frame it was paired with sees confirmed surfaces, is left out
    # (drop_unconfirmed)
    drop_unconfirmed: bool = True
    unconfirmed_min_share: float = 0.5  # share of the plane's mask that must land on the partner's confirmed planes
    unconfirmed_depth_ratio: float = 1.25  # a partner's surface nearer than 1 / ratio of the depth hides the plane

    def __post_init__(self):
        for name in ("max_angle_deg", "max_offset_m", "reassociate_max_angle_deg", "reassociate_max_offset_m",
                     "reassociate_min_overlap", "unconfirmed_min_share"):
            validate.number(getattr(self, name), f"merge option {name}", low=0, low_open=True)
        validate.number(self.unconfirmed_depth_ratio, "merge option unconfirmed_depth_ratio", low=1.0)
        for name in ("split_outliers", "reassociate", "drop_unconfirmed"):
            validate.flag(getattr(self, name), f"merge option {name}")


def robust_plane(
    normals: np.ndarray, offsets: np.ndarray, weights: np.ndarray, *, max_angle_deg: float = 20.0,
    max_offset: float = 0.3,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Area-weighted consensus plane of several observations of one plane, outliers rejected.

    Args:
        normals: ``[m, 3]`` unit normals (same frame, oriented consistently), offsets ``[m]``, weights ``[m] >= 0``.
        max_angle_deg, max_offset: an observation is an inlier when its normal is within the angle and its
            offset within ``max_offset`` (metres) of the plane.

    Returns:
        ``(normal [3], offset, inliers [m] bool)``. Every observation is tried as a hypothesis; the one with
        the most inliers wins (ties: the larger inlier weight, then the first) and the plane is the
        weighted mean of its inliers, refit once against its own inlier set.
    """
    N = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(offsets, dtype=np.float64).reshape(-1)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if not (len(N) == len(d) == len(w)) or len(N) == 0:
        raise ValueError(f"robust_plane needs m >= 1 matching normals {N.shape}, offsets {d.shape}, weights {w.shape}")
    w = np.maximum(w, 1e-12)  # a zero-area observation still counts as itself
    cos_thr = np.cos(np.radians(max_angle_deg))

    def inliers_of(n, off):
        return (N @ n >= cos_thr) & (np.abs(d - off) <= max_offset)

    ok = (N @ N.T >= cos_thr) & (np.abs(d[:, None] - d[None, :]) <= max_offset)  # [m, m]: i inlier of hypothesis j
    # each hypothesis has its own observation at least (a zero or NaN normal is within no angle, not even of itself),
    # so the consensus is never empty and merge_track_planes' loop always shrinks its set
    ok[np.diag_indices(len(N))] = True
    # consensus counts observations (one large but wrong observation must not outvote several agreeing ones);
    # the inlier weight only breaks ties
    support = ok.sum(0) + (w @ ok) / (w.sum() * 1.001)
    inl = ok[:, int(np.argmax(support))]
    n, off = None, 0.0
    for _ in range(2):
        s = N[inl].T @ w[inl]
        n = s / max(np.linalg.norm(s), 1e-12)
        off = float(w[inl] @ d[inl] / w[inl].sum())
        new = inliers_of(n, off)
        if not new.any():  # the mean left every observation: keep the hypothesis' set
            break
        inl = new
    return n, off, inl


def merge_track_planes(
    tracks: Sequence[tuple[Observation, ...]], summaries: Sequence[FrameSummary], world_from_cam: np.ndarray, *,
    max_angle_deg: float = 20.0, max_offset: float = 0.3, split_outliers: bool = True,
) -> list[TrackPlane]:
    """World plane of every track: a :class:`~seqplanes.types.TrackPlane` each, ordered by first observation.

    Each observation's camera-frame plane is moved into the world by its frame's pose and the track's plane
    is :func:`robust_plane` of them. With ``split_outliers`` the observations it rejects leave the track and
    form tracks of their own (the same consensus, repeated on what is left): a wrong match then costs a split
    track instead of a wrong plane. Without it they stay in the track but do not shape its plane.
    """
    out = []
    for obs in tracks:
        frames = [f for f, _ in obs]
        ks = [k for _, k in obs]
        nc = np.stack([summaries[f].normals[k] for f, k in obs])
        dc = np.array([summaries[f].offsets[k] for f, k in obs])
        w = np.array([summaries[f].weights[k] for f, k in obs])
        nw, dw = geometry.transform_plane_oriented(world_from_cam[frames], nc, dc)
        idx = np.arange(len(obs))
        for _ in range(len(obs)):  # each round takes at least one observation (robust_plane's inliers are never empty)
            n, off, inl = robust_plane(nw[idx], dw[idx], w[idx], max_angle_deg=max_angle_deg, max_offset=max_offset)
            if not split_outliers:
                out.append(TrackPlane(tuple(obs), n, off))
                break
            out.append(TrackPlane(tuple((frames[i], ks[i]) for i in idx[inl]), n, off))
            idx = idx[~inl]
            if not len(idx):
                break
    out.sort(key=lambda t: t.observations[0])
    return out


def reassociate_tracks(
    merged: Sequence[TrackPlane], summaries: Sequence[FrameSummary], world_from_cam: np.ndarray, *,
    max_angle_deg: float = 10.0, max_offset: float = 0.15, min_overlap: float = 0.5, max_depth: float = 10.0,
    merge_max_angle_deg: float = 20.0, merge_max_offset: float = 0.3, split_outliers: bool = True,
) -> tuple[list[TrackPlane], dict]:
    """Join tracks of one plane that the pair matches left apart (a missed match, a plane seen again later).

    Two tracks are joined when they share no frame, their world planes agree (within ``max_angle_deg`` and
    ``max_offset`` metres) and their extents overlap by at least ``min_overlap`` of the smaller one; the most
    alike candidates (plane distance relative to the limits, plus ``1 - IoU`` of the extents) are joined first,
    never two planes of one frame in a track. Joined tracks get their plane re-merged
    (:func:`merge_track_planes`, which with ``split_outliers`` may split them again). Returns ``(merged tracks,
    {"joined": count})``.

    Surfaces a few millimetres proud of another (a picture on its wall, a rug) seen in different frames are
    joined too: no plane threshold a predictor can meet tells them apart. (Their mean colours do not either: on
    synthetic sparse sequences colour distances of same-plane and different-plane candidates overlap widely.)
    """
    T = len(merged)
    if T < 2:
        return list(merged), {"joined": 0}
    N = np.stack([t.normal for t in merged])
    D = np.array([t.offset for t in merged])
    close = (N @ N.T >= np.cos(np.radians(max_angle_deg))) & (np.abs(D[:, None] - D[None, :]) <= max_offset)
    frame_sets = [{f for f, _ in t.observations} for t in merged]
    cand_i, cand_j = np.nonzero(np.triu(close, 1))
    cand = [(i, j) for i, j in zip(cand_i.tolist(), cand_j.tolist()) if frame_sets[i].isdisjoint(frame_sets[j])]
    if not cand:
        return list(merged), {"joined": 0}
    outlines: dict[int, tuple] = {}

    def outline(i):
        if i not in outlines:
            outlines[i] = track_outline(merged[i], summaries, world_from_cam, max_depth=max_depth, simplify_m=0.0)
        return outlines[i]

    scored = []
    for i, j in cand:
        (gi, (oi, e1i, e2i)), (gj, (oj, e1j, e2j)) = outline(i), outline(j)
        if gi.is_empty or gj.is_empty:
            continue
        # j's plane coordinates -> i's: both planes are nearly the same, so the orthogonal projection is safe
        m = [e1j @ e1i, e2j @ e1i, e1j @ e2i, e2j @ e2i, (oj - oi) @ e1i, (oj - oi) @ e2i]
        inter = gi.intersection(shapely.affinity.affine_transform(gj, m)).area
        if inter < min_overlap * min(gi.area, gj.area):
            continue
        # best candidates first: most alike planes, then largest IoU (a picture inside its wall overlaps the
        # wall's other track completely, but with a small IoU and a slightly different offset)
        iou = inter / max(gi.area + gj.area - inter, 1e-12)
        angle = np.degrees(np.arccos(np.clip(N[i] @ N[j], -1.0, 1.0)))
        scored.append((angle / max_angle_deg + abs(D[i] - D[j]) / max_offset + (1.0 - iou), i, j))
    scored.sort()
    uf = FrameDisjointUnionFind(frame_sets)
    joined = sum(1 for _, i, j in scored if uf.find(i) != uf.find(j) and uf.union(i, j))
    if not joined:
        return list(merged), {"joined": 0}
    groups: dict[int, list[int]] = {}
    for i in range(T):
        groups.setdefault(uf.find(i), []).append(i)
    out = []
    for members in groups.values():
        if len(members) == 1:
            out.append(merged[members[0]])
            continue
        obs = tuple(sorted(o for i in members for o in merged[i].observations))
        out.extend(merge_track_planes([obs], summaries, world_from_cam, max_angle_deg=merge_max_angle_deg,
                                      max_offset=merge_max_offset, split_outliers=split_outliers))
    out.sort(key=lambda t: t.observations[0])
    return out, {"joined": joined}
