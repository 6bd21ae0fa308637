"""Track planes: the robust merge of a track's observations into one world plane (observations that disagree leave
the track), the re-association of tracks of one plane that the pair matches left apart, and the join of finished
tracks of one surface that lie side by side.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import shapely
import shapely.affinity
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from seqplanes import geometry, validate
from seqplanes.fusion.extents import (
    FAR_CLIP,
    DepthClip,
    extent_on_plane,
    mesh_centroid,
    plane_basis,
    track_outline,
    triangulate_extent,
    union_polygons,
)
from seqplanes.fusion.tracks import FrameDisjointUnionFind
from seqplanes.types import FrameSummary, Observation, PlaneTrack, TrackPlane


@dataclass(frozen=True)
class MergeOptions:
    """Track planes (:func:`merge_track_planes`), re-association (:func:`reassociate_tracks`) and the join of one
    surface's finished tracks (:func:`join_coplanar`)."""

    # an observation within both limits of the consensus is an inlier
    max_angle_deg: float = 20.0
    max_offset_m: float = 0.3
    split_outliers: bool = True  # rejected observations leave the track and form their own
    # joining tracks of one plane that the matches left apart (same world plane, overlapping extents)
    reassociate: bool = True
    reassociate_max_angle_deg: float = 10.0
    reassociate_max_offset_m: float = 0.15
    reassociate_min_overlap: float = 0.5  # share of the smaller extent
    # joining the finished tracks (extents carved) whose planes agree within these limits and whose extents touch or
    # overlap, frames shared or not: the network splits one floor or wall into several segments, and their tracks
    # lie side by side a few degrees apart (join_coplanar; 0 degrees: never)
    join_max_angle_deg: float = 8.0
    join_max_offset_m: float = 0.08
    join_max_gap_m: float = 0.1
    # a plane only one frame has, where a frame it was paired with sees confirmed surfaces, is left out
    # (drop_unconfirmed)
    drop_unconfirmed: bool = True
    unconfirmed_min_share: float = 0.5  # share of the plane's mask that must land on the partner's confirmed planes
    unconfirmed_depth_ratio: float = 1.25  # a partner's surface nearer than 1 / ratio of the depth hides the plane

    def __post_init__(self):
        for name in ("max_angle_deg", "max_offset_m", "reassociate_max_angle_deg", "reassociate_max_offset_m",
                     "reassociate_min_overlap", "unconfirmed_min_share"):
            validate.number(getattr(self, name), f"merge option {name}", low=0, low_open=True)
        validate.number(self.join_max_angle_deg, "merge option join_max_angle_deg", low=0, high=90)
        for name in ("join_max_offset_m", "join_max_gap_m"):
            validate.number(getattr(self, name), f"merge option {name}", low=0)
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
    max_angle_deg: float = 10.0, max_offset: float = 0.15, min_overlap: float = 0.5, clip: DepthClip = FAR_CLIP,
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
            outlines[i] = track_outline(merged[i], summaries, world_from_cam, clip=clip, simplify_m=0.0)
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


def join_coplanar(tracks: Sequence[PlaneTrack], summaries: Sequence[FrameSummary], *, max_angle_deg: float = 8.0,
                  max_offset: float = 0.08, max_gap: float = 0.1, simplify_m: float = 0.01
                  ) -> tuple[list[PlaneTrack], int]:
    """Finished tracks (extents made and carved) of one surface joined into one: ``(tracks, joined)``, renumbered.

    Two tracks belong together when their planes agree within ``max_angle_deg`` and ``max_offset`` (the offsets'
    difference) and their extents, on the plane, lie within ``max_gap`` of each other (touch or overlap). The network
    splits one floor or wall into several segments, so its tracks end side by side a few degrees apart, and since
    those segments can share frames, :func:`reassociate_tracks` (frames disjoint, extents overlapping by half) does
    not join them. A group (chained pairs) keeps a member only while it stays within the limits of the group's
    plane (:func:`_group_plane`). The joined extent is the union of the members' extents moved onto that plane; a
    frame that has a plane in two members keeps the observation of the larger (a track has one observation per
    frame); the colour is the members' area-weighted mean.
    """
    T = len(tracks)
    if T < 2 or max_angle_deg <= 0:
        return list(tracks), 0
    N = np.stack([np.asarray(t.normal, np.float64) for t in tracks])
    D = np.array([t.offset for t in tracks], np.float64)
    close = (N @ N.T >= np.cos(np.radians(max_angle_deg))) & (np.abs(D[:, None] - D[None, :]) <= max_offset)
    touching = [(i, j) for i, j in zip(*np.nonzero(np.triu(close, 1)), strict=True)
                if _gap(tracks[i], tracks[j], plane_basis(N[i], D[i])) <= max_gap]
    if not touching:
        return list(tracks), 0
    i, j = np.array(touching).T
    _, label = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(T, T)), directed=False)
    centres = np.stack([mesh_centroid(t) for t in tracks])
    out: list[tuple[int, PlaneTrack]] = []  # (first member's index, track): the tracks' order is kept
    joined = 0
    for group in range(int(label.max()) + 1):
        members = np.flatnonzero(label == group).tolist()
        kept = _group_members(tracks, centres, members, max_angle_deg, max_offset) if len(members) > 1 else []
        if len(kept) > 1:
            out.append((kept[0], _joined(tracks, centres, kept, summaries, simplify_m)))
            joined += len(kept) - 1
        out.extend((i, tracks[i]) for i in members if i not in kept or len(kept) < 2)
    out.sort(key=lambda it: it[0])
    return [replace(t, track_id=k) for k, (_, t) in enumerate(out)], joined


def _gap(a: PlaneTrack, b: PlaneTrack, basis: tuple[np.ndarray, np.ndarray, np.ndarray]) -> float:
    """Distance between two tracks' extents on the plane of ``basis`` (inf where either has none)."""
    if not (len(a.faces) and len(b.faces)):
        return float("inf")
    return float(extent_on_plane(a, basis).distance(extent_on_plane(b, basis)))


def _group_plane(tracks: Sequence[PlaneTrack], centres: np.ndarray, members: Sequence[int]
                 ) -> tuple[np.ndarray, float]:
    """``(normal, offset)`` of a group of tracks: the members' normals and their extents' centroids (``centres``,
    one per track) weighted by their areas."""
    w = np.array([max(tracks[i].area_m2, 1e-12) for i in members])
    normal = sum(wi * np.asarray(tracks[i].normal, np.float64) for wi, i in zip(w, members, strict=True))
    normal = normal / np.linalg.norm(normal)
    return normal, float(w @ (centres[members] @ normal) / w.sum())


def _group_members(tracks: Sequence[PlaneTrack], centres: np.ndarray, members: Sequence[int], max_angle_deg: float,
                   max_offset: float) -> list[int]:
    """The members (sorted) that stay within the limits of the group's plane: the farthest one beyond them leaves
    and the plane is made again, until all are within (or one is left)."""
    members = sorted(members)
    while len(members) > 1:
        normal, offset = _group_plane(tracks, centres, members)
        angle = [np.degrees(np.arccos(np.clip(float(tracks[i].normal @ normal), -1.0, 1.0))) / max_angle_deg
                 for i in members]
        gap = [abs(float(centres[i] @ normal) - offset) / max(max_offset, 1e-12) for i in members]
        worst = int(np.argmax(np.maximum(angle, gap)))
        if max(angle[worst], gap[worst]) <= 1.0:
            break
        members.pop(worst)
    return members


def _joined(tracks: Sequence[PlaneTrack], centres: np.ndarray, members: Sequence[int],
            summaries: Sequence[FrameSummary], simplify_m: float) -> PlaneTrack:
    """One track of ``members`` on their group's plane (:func:`join_coplanar`)."""
    normal, offset = _group_plane(tracks, centres, members)
    basis = plane_basis(normal, offset)
    union = union_polygons([extent_on_plane(tracks[i], basis) for i in members])
    if simplify_m > 0:
        union = union.simplify(simplify_m, preserve_topology=True)
    vertices, faces = triangulate_extent(union, basis)
    best: dict[int, tuple[float, int]] = {}  # frame -> (weight, plane) of its largest observation
    for i in members:
        for f, k in tracks[i].observations:
            w = float(summaries[f].weights[k])
            if f not in best or w > best[f][0]:
                best[f] = (w, k)
    areas = np.array([max(tracks[i].area_m2, 1e-12) for i in members])
    color = np.stack([np.asarray(tracks[i].color, np.float64) for i in members]).T @ areas / areas.sum()
    first = tracks[members[0]]
    return replace(first, normal=normal, offset=offset, observations=tuple((f, k) for f, (_, k) in sorted(
        best.items())), vertices=vertices, faces=faces, color=np.clip(np.round(color), 0, 255).astype(np.uint8),
        area_m2=float(union.area), vertex_colors=None)
