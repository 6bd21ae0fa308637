"""Per-track world planes and extents: robust merging of the observations' planes, mask polygons, meshes.

A frame is reduced to a :class:`FrameSummary` (planes, mask outlines, colours) as soon as it is encoded, so
fusion never needs the images again; a track's extent is the union of its outlines back-projected onto its plane.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.affinity
import trimesh
from shapely.geometry import MultiPolygon, Polygon

from seqplanes import geometry, validate
from seqplanes.fusion.tracks import FrameDisjointUnionFind
from seqplanes.progress import Progress, no_progress
from seqplanes.types import FramePlanes, FrameSummary, Observation, PlaneTrack, TrackPlane

_EMPTY = Polygon()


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


@dataclass(frozen=True)
class ExtentOptions:
    """Track extents (:func:`track_extents`)."""

    max_depth_m: float = 10.0  # outlines are clipped where the plane is farther than this from the camera
    simplify_m: float = 0.01  # tolerance of the fused world outline, metres

    def __post_init__(self):
        validate.number(self.max_depth_m, "extent option max_depth_m", low=0, low_open=True)
        validate.number(self.simplify_m, "extent option simplify_m", low=0)


# --------------------------------------------------------------------------------------------------
# Per-frame: outlines and colours
# --------------------------------------------------------------------------------------------------


def _drop_small(geom, min_area: float):
    """Remove polygon parts and holes smaller than ``min_area`` from a (Multi)Polygon."""
    parts = geom.geoms if isinstance(geom, MultiPolygon) else [geom]
    kept = []
    for part in parts:
        if part.is_empty or part.area < min_area:
            continue
        holes = [h for h in part.interiors if Polygon(h).area >= min_area]
        kept.append(Polygon(part.exterior, holes))
    if not kept:
        return _EMPTY
    return kept[0] if len(kept) == 1 else MultiPolygon(kept)


def mask_outlines(segmentation: np.ndarray, num_planes: int, simplify_px: float = 1.0, min_area_px: float = 4.0):
    """Outline of every plane's mask as a shapely (Multi)Polygon with holes, in pixel coordinates.

    Args:
        segmentation: ``[H, W]`` int plane index per pixel, ``-1`` (or anything outside ``[0, P)``) elsewhere.
        num_planes: ``P``.
        simplify_px: Douglas-Peucker tolerance (pixels); 1 px removes the pixel staircase of slanted edges
            while keeping the outline within a pixel of the mask.
        min_area_px: parts and holes smaller than this (pixels) are dropped (speckle).

    Returns:
        a tuple of ``P`` geometries; pixel ``(u, v)`` covers ``[u, u+1] x [v, v+1]``, so a mask of columns
        ``u0..u1-1`` and rows ``v0..v1-1`` has the outline ``box(u0, v0, u1, v1)``.
    """
    seg = np.asarray(segmentation)
    if seg.ndim != 2:
        raise ValueError(f"segmentation must be [H, W], got {seg.shape}")
    H, W = seg.shape
    padded = np.full((H, W + 2), -1, dtype=np.int64)
    padded[:, 1:-1] = seg
    padded[(padded < 0) | (padded >= num_planes)] = -1
    # horizontal runs: a boundary at x between columns x-1 and x; consecutive boundaries of a row bound a run
    rows, xs = np.nonzero(padded[:, 1:] != padded[:, :-1])
    same_row = rows[:-1] == rows[1:]
    v, u0, u1 = rows[:-1][same_row], xs[:-1][same_row], xs[1:][same_row]
    label = padded[v, u0 + 1]
    keep = label >= 0
    v, u0, u1, label = v[keep], u0[keep], u1[keep], label[keep]
    # stack identical runs of consecutive rows into one rectangle: far fewer boxes for the union
    order = np.lexsort((v, u1, u0, label))
    v, u0, u1, label = v[order], u0[order], u1[order], label[order]
    new = np.ones(len(v), dtype=bool)
    new[1:] = (label[1:] != label[:-1]) | (u0[1:] != u0[:-1]) | (u1[1:] != u1[:-1]) | (v[1:] != v[:-1] + 1)
    group = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    last_v = np.zeros(len(first), dtype=np.int64)
    np.maximum.at(last_v, group, v)
    boxes = shapely.box(u0[first], v[first], u1[first], last_v + 1)
    box_label = label[first]
    out = []
    for k in range(num_planes):
        sel = boxes[box_label == k]
        if len(sel) == 0:
            out.append(_EMPTY)
            continue
        geom = shapely.union_all(sel)
        if simplify_px > 0:
            simple = geom.simplify(simplify_px, preserve_topology=True)
            # a sliver one or two pixels wide collapses under simplification: keep its pixel outline then
            geom = simple if simple.area >= 0.8 * geom.area else geom
        out.append(_drop_small(geom, min_area_px))
    return tuple(out)


def plane_colors(image: np.ndarray, segmentation: np.ndarray, num_planes: int) -> np.ndarray:
    """Mean colour ``[P, 3]`` (float, 0-255) of each plane's pixels; the image is sampled at the nearest pixel
    when its size differs from the segmentation's. Planes without pixels get grey (128)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3], got {image.shape}")
    h, w = segmentation.shape
    H, W = image.shape[:2]
    if (H, W) != (h, w):
        rows = np.minimum(((np.arange(h) + 0.5) * H / h).astype(np.int64), H - 1)
        cols = np.minimum(((np.arange(w) + 0.5) * W / w).astype(np.int64), W - 1)
        image = image[rows][:, cols]
    seg = segmentation.ravel()
    ok = (seg >= 0) & (seg < num_planes)
    lab = seg[ok]
    count = np.bincount(lab, minlength=num_planes)[:num_planes].astype(np.float64)
    pix = image.reshape(-1, 3)[ok].astype(np.float64)
    sums = np.stack([np.bincount(lab, weights=pix[:, c], minlength=num_planes)[:num_planes] for c in range(3)], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count[:, None] > 0, sums / count[:, None], 128.0)


def summarize_frame(
    planes: FramePlanes, image: np.ndarray, simplify_px: float = 1.0, min_area_px: float = 4.0
) -> FrameSummary:
    """Reduce one frame to what fusion needs: planes, merge weights, mask outlines and colours."""
    P = planes.num_planes
    h, w = planes.segmentation.shape
    return FrameSummary(
        K=np.asarray(planes.K, dtype=np.float64),
        width=int(w),
        height=int(h),
        normals=np.asarray(planes.normals, dtype=np.float64).reshape(P, 3),
        offsets=np.asarray(planes.offsets, dtype=np.float64).reshape(P),
        weights=np.asarray(planes.areas, dtype=np.float64) * np.asarray(planes.scores, dtype=np.float64),
        outlines=mask_outlines(planes.segmentation, P, simplify_px, min_area_px),
        colors=plane_colors(image, planes.segmentation, P),
        areas=np.asarray(planes.areas, dtype=np.int64).reshape(P),
    )


# --------------------------------------------------------------------------------------------------
# Per-track: robust world plane
# --------------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------------
# Per-track: extent polygons and meshes
# --------------------------------------------------------------------------------------------------


def plane_basis(normal: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(origin [3], e1 [3], e2 [3])`` of plane ``n . X = offset``: the foot of the world origin and an
    orthonormal basis with ``e1 x e2 = n``, chosen deterministically from ``n``."""
    n = np.asarray(normal, dtype=np.float64)
    helper = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    return n * offset, e1, np.cross(n, e1)


def _clip_halfplane(geom, g: np.ndarray, c: float):
    """``geom`` intersected with ``{(x, y): g0 x + g1 y + g2 >= c}`` (Sutherland-Hodgman on its bounding box)."""
    if geom.is_empty:
        return geom
    x0, y0, x1, y1 = geom.bounds
    box = [(x0 - 1, y0 - 1), (x1 + 1, y0 - 1), (x1 + 1, y1 + 1), (x0 - 1, y1 + 1)]
    val = [g[0] * x + g[1] * y + g[2] - c for x, y in box]
    if min(val) >= 0:
        return geom
    clipped = []
    for i in range(4):
        (p, vp), (q, vq) = (box[i], val[i]), (box[(i + 1) % 4], val[(i + 1) % 4])
        if vp >= 0:
            clipped.append(p)
        if (vp >= 0) != (vq >= 0):
            s = vp / (vp - vq)
            clipped.append((p[0] + s * (q[0] - p[0]), p[1] + s * (q[1] - p[1])))
    if len(clipped) < 3:
        return _EMPTY
    return geom.intersection(Polygon(clipped))


def outline_on_plane(
    outline, K: np.ndarray, world_from_cam: np.ndarray, normal: np.ndarray, offset: float, *,
    basis: tuple[np.ndarray, np.ndarray, np.ndarray], max_depth: float = 10.0,
):
    """Back-project a pixel-coordinate outline onto the world plane ``(normal, offset)``.

    The rays through the outline's vertices are intersected with the plane (a homography, so straight edges
    stay straight) and expressed in the plane's 2D ``basis`` (see :func:`plane_basis`), in metres. The part of
    the outline whose depth on the plane is beyond ``max_depth`` (or behind the camera) is clipped first, so a
    mask reaching the plane's horizon does not become an unbounded polygon. Returns a shapely geometry
    (empty when the camera sees the plane's back).
    """
    n_c, d_c = geometry.transform_plane_oriented(geometry.invert(world_from_cam), normal, offset)
    if outline.is_empty or d_c <= 1e-9:
        return _EMPTY
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    g = Kinv.T @ n_c  # n_c . ray(x, y) = g . [x, y, 1]; depth = d_c / that
    geom = _clip_halfplane(outline, g, d_c / max_depth)
    if geom.is_empty:
        return _EMPTY
    origin, e1, e2 = basis
    R, t = world_from_cam[:3, :3], world_from_cam[:3, 3]

    def to_plane(xy: np.ndarray) -> np.ndarray:
        rays = np.column_stack([xy, np.ones(len(xy))]) @ Kinv.T
        X_w = (rays * (d_c / (rays @ n_c))[:, None]) @ R.T + t - origin
        return np.column_stack([X_w @ e1, X_w @ e2])

    return shapely.make_valid(shapely.transform(geom, to_plane))


def triangulate_extent(geom, basis: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of a plane-coordinate (Multi)Polygon with holes, lifted to 3D.

    Returns ``(vertices [V, 3], faces [F, 3] int64)``; faces are wound so their normal is ``-e1 x e2`` (it
    faces the cameras, which look along ``+normal``).
    """
    origin, e1, e2 = basis
    parts = [p for p in getattr(geom, "geoms", [geom]) if isinstance(p, Polygon) and not p.is_empty]
    verts, faces, base = [], [], 0
    for part in parts:
        v2, f = trimesh.creation.triangulate_polygon(part)
        if len(f) == 0:
            continue
        # earcut keeps each ring's closing vertex twice; merge exact duplicates
        v2, inverse = np.unique(np.asarray(v2, dtype=np.float64), axis=0, return_inverse=True)
        f = inverse.reshape(-1)[np.asarray(f)]
        a, b, c = v2[f[:, 0]], v2[f[:, 1]], v2[f[:, 2]]
        ccw = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) > 0
        f = np.where(ccw[:, None], f[:, ::-1], f)
        verts.append(origin + v2[:, :1] * e1 + v2[:, 1:] * e2)
        faces.append(f + base)
        base += len(v2)
    if not faces:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(verts), np.concatenate(faces).astype(np.int64)


def track_outline(
    track: TrackPlane, summaries: Sequence[FrameSummary], world_from_cam: np.ndarray, *, max_depth: float = 10.0,
    simplify_m: float = 0.01,
):
    """``(outline, basis)``: union of the observations' outlines on the track's plane, in the plane's 2D ``basis``."""
    normal, offset = track.normal, track.offset
    basis = plane_basis(normal, offset)
    pieces = [
        outline_on_plane(summaries[f].outlines[k], summaries[f].K, world_from_cam[f], normal, offset, basis=basis,
                         max_depth=max_depth)
        for f, k in track.observations
    ]
    pieces = [p for p in pieces if not p.is_empty]
    union = shapely.union_all(pieces) if pieces else _EMPTY
    if simplify_m > 0 and not union.is_empty:
        union = union.simplify(simplify_m, preserve_topology=True)
    return _polygonal(union), basis


def track_color(obs: Sequence[Observation], summaries: Sequence[FrameSummary]) -> np.ndarray:
    """Mean colour ``[3]`` (float, 0-255) of a track: its observations' colours weighted like its plane."""
    w = np.array([summaries[f].weights[k] for f, k in obs]) + 1e-12
    return np.stack([summaries[f].colors[k] for f, k in obs]).T @ w / w.sum()


def track_extents(
    merged: Sequence[TrackPlane], summaries: Sequence[FrameSummary], world_from_cam: np.ndarray, *,
    max_depth: float = 10.0, simplify_m: float = 0.01, progress: Progress | None = None,
) -> list[PlaneTrack]:
    """:class:`PlaneTrack` of every merged track: extent = union of the observations' outlines on its plane.

    ``simplify_m`` is the Douglas-Peucker tolerance (metres) of the union. The colour is the weight-averaged
    mean colour of the observations; ``area_m2`` the area of the union.
    """
    progress = progress or no_progress
    tracks = []
    for track_id, track in enumerate(progress(merged, desc="extents", total=len(merged))):
        union, basis = track_outline(track, summaries, world_from_cam, max_depth=max_depth, simplify_m=simplify_m)
        vertices, faces = triangulate_extent(union, basis)
        color = track_color(track.observations, summaries)
        tracks.append(
            PlaneTrack(
                track_id=track_id, normal=np.asarray(track.normal, dtype=np.float64), offset=float(track.offset),
                observations=track.observations,
                vertices=vertices, faces=faces, color=np.clip(np.round(color), 0, 255).astype(np.uint8),
                area_m2=float(union.area),
            )
        )
    return tracks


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


def _sample_outline(outline, count: int) -> np.ndarray:
    """About ``count`` points ``[m, 2]`` on a grid inside ``outline`` (pixel coordinates); its representative point
    when the grid misses a sliver, none for an empty outline."""
    if outline.is_empty:
        return np.zeros((0, 2))
    x0, y0, x1, y1 = outline.bounds
    step = max(np.sqrt(outline.area / max(count, 1)), 1e-6)
    xs, ys = np.meshgrid(np.arange(x0 + step / 2, x1, step), np.arange(y0 + step / 2, y1, step))
    xy = np.column_stack([xs.ravel(), ys.ravel()])
    xy = xy[shapely.contains_xy(outline, xy[:, 0], xy[:, 1])]
    if len(xy) == 0:
        pt = outline.representative_point()
        xy = np.array([[pt.x, pt.y]])
    return xy


def confirmed_cover(
    frame: int, k: int, summaries: Sequence[FrameSummary], world_from_cam: np.ndarray, partner: int,
    confirmed: Sequence[int], *, depth_ratio: float = 1.25, samples: int = 200,
) -> float:
    """Share of plane ``k`` of ``frame`` that a ``partner`` frame sees on its ``confirmed`` planes: sample points of
    its mask, on its plane, moved into the partner's camera, that land on one of those planes no nearer than
    ``1 / depth_ratio`` of the point's depth (the same surface, or one the partner sees through the point; a much
    nearer one would hide it from the partner). Counted over the points that land inside the partner's image in
    front of it; 0 when none does (or the mask has no outline)."""
    sf, sg = summaries[frame], summaries[partner]
    rays = geometry.rays_through(sf.K, _sample_outline(sf.outlines[k], samples))
    z_f = geometry.plane_depth_along_rays(rays, sf.normals[k], float(sf.offsets[k]))
    ok = np.isfinite(z_f)
    if not ok.any():
        return 0.0
    X_g = geometry.transform_points(geometry.invert(world_from_cam[partner]) @ world_from_cam[frame],
                                    rays[ok] * z_f[ok][:, None])
    z_s = X_g[:, 2]
    front = z_s > 1e-6
    uv = (X_g[front] / z_s[front][:, None]) @ np.asarray(sg.K, np.float64).T
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= sg.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= sg.height)
    if not inside.any():
        return 0.0
    uv, z_s = uv[inside, :2], z_s[front][inside]
    rays_g = geometry.rays_through(sg.K, uv)
    covered = np.zeros(len(uv), dtype=bool)
    for q in confirmed:
        on = shapely.contains_xy(sg.outlines[q], uv[:, 0], uv[:, 1])
        if on.any():
            z_g = geometry.plane_depth_along_rays(rays_g[on], sg.normals[q], float(sg.offsets[q]))
            covered[on] |= np.isfinite(z_g) & (z_g * depth_ratio >= z_s[on])
    return float(covered.mean())


def drop_unconfirmed(
    merged: Sequence[TrackPlane], summaries: Sequence[FrameSummary], world_from_cam: np.ndarray,
    partners: dict[int, set[int]], *, min_share: float = 0.5, depth_ratio: float = 1.25,
) -> tuple[list[TrackPlane], int]:
    """Leave out the planes that only one frame has where a frame it was paired with sees confirmed surfaces.

    A track of one observation (plane ``k`` of frame ``f``) is dropped when, for some frame paired with ``f``
    (``partners[f]``), at least ``min_share`` of it lands on that frame's planes that other frames confirmed
    (planes in tracks of two or more frames) at the same depth or beyond (:func:`confirmed_cover`): the partner
    saw that place and explained it with surfaces the sequence agrees on, and neither its matcher nor
    re-association (run before) tied the plane to them. Such planes are mostly spurious masks (on held-out
    synthetic video most single-frame tracks overlap no ground-truth plane), and the first-hit rendering of the
    scene lets them hide the surfaces behind them. A plane outside the partner's view, hidden from it by a much
    nearer surface, or where it has no confirmed plane (in sparse pairs a real plane the matcher missed is often
    a single-frame track in the partner too) is kept. Returns ``(kept tracks, number dropped)``.
    """
    confirmed: dict[int, list[int]] = {}  # frame -> its planes in tracks of two or more frames
    for t in merged:
        if len(t.observations) >= 2:
            for g, q in t.observations:
                confirmed.setdefault(g, []).append(q)
    kept, dropped = [], 0
    for t in merged:
        if len(t.observations) == 1:
            f, k = t.observations[0]
            if any(confirmed_cover(f, k, summaries, world_from_cam, g, confirmed[g], depth_ratio=depth_ratio)
                   >= min_share for g in sorted(partners.get(f, ())) if g in confirmed):
                dropped += 1
                continue
        kept.append(t)
    return kept, dropped


def _polygonal(geom):
    """Only the polygon parts of a geometry (``make_valid`` and unions can leave lines and points behind)."""
    if geom.is_empty or isinstance(geom, Polygon | MultiPolygon):
        return geom
    polys = [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon | MultiPolygon)]
    return shapely.union_all(polys) if polys else _EMPTY
