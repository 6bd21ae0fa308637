"""Track extents and meshes: a track's outlines back-projected onto its world plane, their union clipped and
simplified in the plane's 2D frame, triangulated into the mesh the exporters draw; its mean colour.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass, replace

import numpy as np
import shapely
import trimesh
from shapely.geometry import MultiPolygon, Polygon

from seqplanes import geometry, validate
from seqplanes.fusion.summary import EMPTY
from seqplanes.progress import Progress, no_progress
from seqplanes.types import FrameSummary, Observation, PlaneTrack, TrackPlane


@dataclass(frozen=True)
class DepthClip:
    """How deep on its plane an outline reaches from a camera before it is clipped (:func:`outline_on_plane`): at most
    ``max_m`` from the camera and, with ``max_ratio`` > 0, at most ``max_ratio`` times the camera's distance to the
    plane (the rays within a grazing angle of it)."""

    max_m: float = 10.0
    max_ratio: float = 0.0  # 0: no grazing clip

    def __post_init__(self):
        validate.number(self.max_m, "extent option max_depth_m", low=0, low_open=True)
        validate.number(self.max_ratio, "extent option max_depth_ratio", low=0)

    def min_ray_dot(self, distance: float) -> float:
        """The least ``n_c . ray`` (a ray of unit depth) an outline point keeps on a plane ``distance`` from the
        camera: its depth ``distance / (n_c . ray)`` stays within both limits."""
        return max(distance / self.max_m, 1.0 / self.max_ratio if self.max_ratio > 0 else 0.0)


FAR_CLIP = DepthClip()  # the functions' default: 10 m from the camera, no grazing clip


@dataclass(frozen=True)
class ExtentOptions:
    """Track extents (:func:`track_extents`)."""

    max_depth_m: float = 10.0  # outlines are clipped where the plane is farther than this from the camera
    # ... and, where the multi-view stage judged the planes, where it is farther than this times the camera's distance
    # to the plane (0: never, before session 29): a segment seen at a grazing angle, a counter top from 0.7 m above,
    # reached 5-10 m across on its plane (docs/architecture.md, "Grazing outlines")
    max_depth_ratio: float = 4.0
    simplify_m: float = 0.01  # tolerance of the fused world outline, metres
    # a track whose extent (after the carving) is smaller than this is left out where the multi-view stage scored one
    # of its frames (fusion.visibility.drop_small): such fragments were mostly wrong surfaces in front of others
    # (docs/architecture.md, "Small tracks"); 0: all kept
    min_area_m2: float = 0.1
    # ... and one smaller than this (about a 14 cm square: a few of the multi-view search's patches at 2.5 m) is left
    # out even where no frame of it was scored: HoloLens stride 2 0.756 -> 0.760, 123 -> 118 tracks, stride 10 0.177 ->
    # 0.172, every other input the same (docs/architecture.md, "Small tracks", session 28); 0: such tracks all kept
    min_area_unscored_m2: float = 0.02

    def __post_init__(self):
        DepthClip(self.max_depth_m, self.max_depth_ratio)  # validates the two limits
        validate.number(self.simplify_m, "extent option simplify_m", low=0)
        validate.number(self.min_area_m2, "extent option min_area_m2", low=0)
        validate.number(self.min_area_unscored_m2, "extent option min_area_unscored_m2", low=0)

    @property
    def clip(self) -> DepthClip:
        """The outlines' depth clip these options give (:func:`outline_on_plane`)."""
        return DepthClip(self.max_depth_m, self.max_depth_ratio)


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
        return EMPTY
    return geom.intersection(Polygon(clipped))


def outline_on_plane(
    outline, K: np.ndarray, world_from_cam: np.ndarray, normal: np.ndarray, offset: float, *,
    basis: tuple[np.ndarray, np.ndarray, np.ndarray], clip: DepthClip = FAR_CLIP,
):
    """Back-project a pixel-coordinate outline onto the world plane ``(normal, offset)``.

    The rays through the outline's vertices are intersected with the plane (a homography, so straight edges
    stay straight) and expressed in the plane's 2D ``basis`` (see :func:`plane_basis`), in metres. The part of
    the outline whose depth on the plane is beyond ``clip.max_m`` (or behind the camera) is clipped first, so a
    mask reaching the plane's horizon does not become an unbounded polygon; with ``clip.max_ratio`` > 0, also the
    part deeper than that times the camera's distance to the plane (the depth of a plane point is ``d_c / (n_c .
    ray)`` for a ray of unit depth, so each limit is a half-plane of the image, and the two are one: the rays within
    a grazing angle of the plane go with the far ones). Returns a shapely geometry (empty when the camera sees the
    plane's back).
    """
    n_c, d_c = geometry.transform_plane_oriented(geometry.invert(world_from_cam), normal, offset)
    if outline.is_empty or d_c <= 1e-9:
        return EMPTY
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    g = Kinv.T @ n_c  # n_c . ray(x, y) = g . [x, y, 1]; depth = d_c / that
    geom = _clip_halfplane(outline, g, clip.min_ray_dot(d_c))
    if geom.is_empty:
        return EMPTY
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
    track: TrackPlane, summaries: Sequence[FrameSummary], world_from_cam: np.ndarray, *, clip: DepthClip = FAR_CLIP,
    simplify_m: float = 0.01,
):
    """``(outline, basis)``: union of the observations' outlines on the track's plane, in the plane's 2D ``basis``."""
    normal, offset = track.normal, track.offset
    basis = plane_basis(normal, offset)
    pieces = [
        outline_on_plane(summaries[f].outlines[k], summaries[f].K, world_from_cam[f], normal, offset, basis=basis,
                         clip=clip)
        for f, k in track.observations
    ]
    pieces = [p for p in pieces if not p.is_empty]
    union = union_polygons(pieces) if pieces else EMPTY
    if simplify_m > 0 and not union.is_empty:
        union = union.simplify(simplify_m, preserve_topology=True)
    return _polygonal(union), basis


def track_color(obs: Sequence[Observation], summaries: Sequence[FrameSummary]) -> np.ndarray:
    """Mean colour ``[3]`` (float, 0-255) of a track: its observations' colours weighted like its plane."""
    w = np.array([summaries[f].weights[k] for f, k in obs]) + 1e-12
    return np.stack([summaries[f].colors[k] for f, k in obs]).T @ w / w.sum()


def track_extents(
    merged: Sequence[TrackPlane], summaries: Sequence[FrameSummary], world_from_cam: np.ndarray, *,
    clip: DepthClip = FAR_CLIP, simplify_m: float = 0.01, progress: Progress | None = None, carve=None,
) -> list[PlaneTrack]:
    """:class:`PlaneTrack` of every merged track: extent = union of the observations' outlines on its plane.

    ``clip`` limits each outline's depth on the plane (:func:`outline_on_plane`); ``simplify_m`` is the
    Douglas-Peucker tolerance (metres) of the union. The colour is the weight-averaged
    mean colour of the observations; ``area_m2`` the area of the union. ``carve(observations, union, basis)``, when
    given, returns the union with what must go cut out (``fusion.visibility.Carver``).
    """
    progress = progress or no_progress
    tracks = []
    for track_id, track in enumerate(progress(merged, desc="extents", total=len(merged))):
        union, basis = track_outline(track, summaries, world_from_cam, clip=clip, simplify_m=simplify_m)
        if carve is not None:
            union = _polygonal(carve(track.observations, union, basis))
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


def extent_on_plane(track: PlaneTrack, basis: tuple[np.ndarray, np.ndarray, np.ndarray]):
    """The track's mesh as a shapely geometry in a plane's 2D ``basis`` (:func:`plane_basis`): its triangles moved
    onto that plane along its normal and unioned (empty without faces)."""
    faces = np.asarray(track.faces, np.int64).reshape(-1, 3)
    if not len(faces):
        return EMPTY
    origin, e1, e2 = basis
    rel = np.asarray(track.vertices, np.float64).reshape(-1, 3) - origin
    uv = np.column_stack([rel @ e1, rel @ e2])
    return _polygonal(shapely.make_valid(union_polygons(shapely.polygons(uv[faces]))))


DEGENERATE_M2 = 1e-12  # a polygon of less area than this (a micrometre squared) is a line: left out of a retry


def union_polygons(polygons):
    """The union of shapely polygons (a list or array). GEOS's overlay can fail on slivers of zero area (a
    TopologyException, "non-noded intersection", where nearly collinear edges overlap: a mesh's triangles on a real
    HoloLens sequence, ``tests/data/degenerate_triangles.npz``); then the polygons of any area are made valid and
    unioned again, and if that fails too, unioned on a 1e-9 grid (snap rounding). Where the plain union succeeds its
    result is returned as it is."""
    polys = np.asarray(polygons, dtype=object).reshape(-1)
    try:
        return shapely.union_all(polys)
    except shapely.errors.GEOSException:
        pass
    kept = shapely.make_valid(polys[shapely.area(polys) > DEGENERATE_M2])
    try:
        return shapely.union_all(kept)
    except shapely.errors.GEOSException:
        return shapely.union_all(kept, grid_size=1e-9)


def mesh_centroid(track: PlaneTrack) -> np.ndarray:
    """``[3]`` area-weighted centroid of the track's triangles (the mean vertex without faces)."""
    V = np.asarray(track.vertices, np.float64).reshape(-1, 3)
    F = np.asarray(track.faces, np.int64).reshape(-1, 3)
    if not len(F):
        return V.mean(0) if len(V) else np.zeros(3)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    w = np.linalg.norm(np.cross(b - a, c - a), axis=1) + 1e-18
    return ((a + b + c) / 3.0).T @ w / w.sum()


def drawable(tracks: Sequence[PlaneTrack], emptied: Collection = frozenset()) -> tuple[list[PlaneTrack], int]:
    """``(kept, without an extent)``: the tracks with an extent to draw, renumbered. Left out are those whose
    observations are in ``emptied`` (cut whole by the carving, ``fusion.visibility.Carver.emptied``) and those with
    no faces: no outline of theirs lands on their plane in front of the cameras and within the depth limit, so the
    scene has nothing of them (counted apart from ``emptied``)."""
    standing = [t for t in tracks if tuple(t.observations) not in emptied]
    kept = [t for t in standing if len(t.faces)]
    return [replace(t, track_id=i) for i, t in enumerate(kept)], len(standing) - len(kept)


def _polygonal(geom):
    """Only the polygon parts of a geometry (``make_valid`` and unions can leave lines and points behind)."""
    if geom.is_empty or isinstance(geom, Polygon | MultiPolygon):
        return geom
    polys = [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon | MultiPolygon)]
    return shapely.union_all(polys) if polys else EMPTY
