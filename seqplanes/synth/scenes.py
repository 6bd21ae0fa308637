"""Procedural indoor rooms built from planes: walls, floor, ceiling, slopes, steps, box furniture, wall-mounted
boards, plus a few curved (non-planar) objects, lights, and the free space cameras may occupy.

World frame of a room: metres, z up, the floor at z = 0. Every planar surface gets its own global plane id
(>= 1) and a world plane ``normal . X = offset`` whose normal points from the side the surface is seen from
into the surface. Faces of one object that happen to be coplanar (e.g. the fronts of two table legs) keep
separate ids: an id is one connected planar face, as in the ScanNet plane annotations the paper trains on.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import mapbox_earcut
import numpy as np

from seqplanes.synth.materials import Material, sample_material

# --------------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Surface:
    """One geometry of the room: a planar face (``plane_id >= 1``) or a curved object (``plane_id == 0``)."""

    plane_id: int  # global plane id, 0 for non-planar objects
    kind: str  # wall, floor, ceiling, slope, step, table, cabinet, ..., door, picture, board, cap, sphere, ...
    obj: str  # name of the object the face belongs to ("room", "table_2", "sphere_0")
    vertices: np.ndarray  # [V, 3] world
    triangles: np.ndarray  # [T, 3] int32
    material: Material
    normal: np.ndarray  # [3] world plane normal (zeros for curved objects)
    offset: float  # normal . X = offset (world)
    origin: np.ndarray  # [3] texture frame origin; for curved objects the vertical axis point (cx, cy, 0)
    axis_u: np.ndarray  # [3] texture u direction (planes)
    axis_v: np.ndarray  # [3] texture v direction (planes)
    vertex_normals: np.ndarray | None = None  # [V, 3] outward normals for smooth shading of curved objects
    radius: float = 0.0  # curved objects: radius that turns the azimuth into a texture u (metres)
    emission: float = 0.0  # > 0: self-lit (a window onto daylight): radiance = albedo x emission, no shading
    # meshes (catalogue furniture): per-triangle linear albedo [T, 3] that replaces the material's texture (planes
    # then bake light only); a non-planar mesh part also needs vertex_normals [V, 3] per corner (unindexed)
    tri_albedo: np.ndarray | None = None
    gloss: float = 0.0  # strength of a mild specular highlight of the point lights (planes; 0 = matte)
    # uv-textured meshes: per-triangle index into ``textures`` (objects.UvTexture, a modulation of tri_albedo with
    # mean 1; -1 = none) and the triangle corners' texture coordinates [T, 3, 2]
    tri_texture: np.ndarray | None = None
    tri_uv: np.ndarray | None = None
    textures: tuple = ()

    @property
    def is_plane(self) -> bool:
        return self.plane_id > 0

    @property
    def is_mesh(self) -> bool:
        """A non-planar part of a mesh object: shaded with baked per-corner light and per-triangle albedo."""
        return not self.is_plane and self.tri_albedo is not None

    def uv(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Texture coordinates (metres) of world points ``X [P, 3]`` on this surface."""
        if self.is_plane:
            d = X - self.origin
            return d @ self.axis_u, d @ self.axis_v
        az = np.arctan2(X[:, 1] - self.origin[1], X[:, 0] - self.origin[0])
        return az * self.radius, X[:, 2]

    def uv_extent(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """(u range, v range) covered by the surface."""
        if self.is_plane:
            u, v = self.uv(self.vertices)
            return (float(u.min()), float(u.max())), (float(v.min()), float(v.max()))
        z = self.vertices[:, 2]
        return (-math.pi * self.radius, math.pi * self.radius), (float(z.min()), float(z.max()))


@dataclass(frozen=True)
class Obstacle:
    """A convex footprint (CCW ``[k, 2]``) occupied from the floor up to ``top`` metres."""

    polygon: np.ndarray
    top: float


@dataclass(frozen=True)
class Room:
    """A generated room: its surfaces (index = renderer geometry id), lights and free-space description."""

    seed: int
    surfaces: tuple[Surface, ...]
    floor_polygon: np.ndarray  # [P, 2] CCW
    height: float  # height of the flat ceiling
    obstacles: tuple[Obstacle, ...]
    lights: np.ndarray  # [L, 3] world positions of point lights
    light_rgb: np.ndarray  # [L, 3] intensity per channel (irradiance at 1 m, facing the light)
    ambient: np.ndarray  # [3] ambient irradiance
    manhattan: bool
    slope: tuple | None = None  # (edge point [2], inward unit normal [2], low height, tan(angle)) or None
    info: dict = field(default_factory=dict)
    placements: tuple = ()  # furnished rooms: the placed objects (``synth.furnish.Placement``)

    @property
    def num_planes(self) -> int:
        return len({s.plane_id for s in self.surfaces if s.is_plane})

    def plane_table(self) -> list[dict]:
        """planes.json entries: ``{"id", "normal", "offset", "kind", "object"}`` for every plane, by id (a plane
        of a mesh may be drawn as several surfaces, one per material; it is listed once)."""
        seen: set[int] = set()
        out = []
        for s in self.surfaces:
            if s.is_plane and s.plane_id not in seen:
                seen.add(s.plane_id)
                out.append({"id": s.plane_id, "normal": [float(x) for x in s.normal], "offset": float(s.offset),
                            "kind": s.kind, "object": s.obj})
        return out

    def ceiling_at(self, xy: np.ndarray) -> np.ndarray:
        """Ceiling height ``[N]`` above floor points ``xy [N, 2]`` (the sloped part included)."""
        return _room_ceiling(np.atleast_2d(xy), self.height, self.slope)

    def free(self, X: np.ndarray, wall_margin: float = 0.35, margin: float = 0.3) -> np.ndarray:
        """Which points ``X [N, 3]`` a camera may occupy: inside the walls by ``wall_margin``, ``margin`` below the
        ceiling and clear of every obstacle whose top is above ``z - margin``. Returns ``[N]`` bool."""
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        xy = X[:, :2]
        ok = point_in_polygon(xy, self.floor_polygon) & (polygon_edge_distance(xy, self.floor_polygon) >= wall_margin)
        ok &= X[:, 2] <= self.ceiling_at(xy) - margin
        ok &= X[:, 2] >= margin
        for origins, normals, tops in self._obstacle_edges:
            # signed distance (lower bound) to every obstacle at once: [N, O]
            d = np.einsum("nokc,okc->nok", xy[:, None, None, :] - origins[None], normals).max(axis=2)
            ok &= ~((d < margin) & (tops[None, :] > X[:, 2:3] - margin)).any(axis=1)
        return ok

    @functools.cached_property
    def _obstacle_edges(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Obstacles grouped by vertex count: (edge origins [O, k, 2], outward unit normals [O, k, 2], tops [O])."""
        groups: dict[int, list[Obstacle]] = {}
        for ob in self.obstacles:
            groups.setdefault(len(ob.polygon), []).append(ob)
        out = []
        for obs in groups.values():
            a = np.stack([o.polygon for o in obs])
            e = np.roll(a, -1, axis=1) - a
            n = np.stack([e[..., 1], -e[..., 0]], -1) / np.linalg.norm(e, axis=-1, keepdims=True)
            out.append((a, n, np.array([o.top for o in obs])))
        return out


# --------------------------------------------------------------------------------------------------
# 2D polygon helpers (vectorised over query points)
# --------------------------------------------------------------------------------------------------


def point_in_polygon(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd test of points ``[N, 2]`` against a simple polygon ``[P, 2]``; ``[N]`` bool."""
    x, y = xy[:, 0:1], xy[:, 1:2]
    a = poly
    b = np.roll(poly, -1, axis=0)
    cond = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return (np.count_nonzero(cond & (x < xint), axis=1) % 2) == 1


def polygon_edge_distance(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance ``[N]`` from points ``[N, 2]`` to the nearest edge of a polygon ``[P, 2]``."""
    a = poly[None]
    ab = np.roll(poly, -1, axis=0)[None] - a
    ap = xy[:, None] - a
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    d = ap - t[..., None] * ab
    return np.sqrt((d * d).sum(-1)).min(axis=1)


def convex_signed_distance(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Lower bound of the signed distance ``[N]`` to a convex CCW polygon: negative inside, max over edge lines."""
    a = poly
    e = np.roll(poly, -1, axis=0) - a
    n_out = np.stack([e[:, 1], -e[:, 0]], -1) / np.linalg.norm(e, axis=1, keepdims=True)
    return ((xy[:, None] - a[None]) * n_out[None]).sum(-1).max(axis=1)


def _convex_overlap(p: np.ndarray, q: np.ndarray, gap: float = 0.0) -> bool:
    """Separating-axis test of two convex polygons, grown by ``gap``."""
    for poly in (p, q):
        e = np.roll(poly, -1, axis=0) - poly
        axes = np.stack([e[:, 1], -e[:, 0]], -1) / np.linalg.norm(e, axis=1, keepdims=True)
        for ax in axes:
            pa, qa = p @ ax, q @ ax
            if pa.max() + gap <= qa.min() or qa.max() + gap <= pa.min():
                return False
    return True


def _polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _is_convex(poly: np.ndarray) -> bool:
    e = np.roll(poly, -1, axis=0) - poly
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    return bool(np.all(cross > -1e-9))


# --------------------------------------------------------------------------------------------------
# floor plans
# --------------------------------------------------------------------------------------------------


def _plan_manhattan(rng: np.random.Generator) -> np.ndarray:
    w, d = rng.uniform(3.0, 7.0), rng.uniform(3.0, 6.0)
    r = rng.random()
    if r < 0.45:
        return np.array([[0, 0], [w, 0], [w, d], [0, d]], float)
    if r < 0.75:  # L shape: one corner cut out (6 walls)
        cx, cy = rng.uniform(0.45, 0.7) * w, rng.uniform(0.45, 0.7) * d
        return np.array([[0, 0], [w, 0], [w, cy], [cx, cy], [cx, d], [0, d]], float)
    if r < 0.88:  # U shape: a notch in one long wall (8 walls)
        x1 = rng.uniform(0.3, 0.4) * w
        x2 = x1 + rng.uniform(0.25, 0.35) * w
        nd = rng.uniform(0.2, 0.35) * d
        return np.array([[0, 0], [w, 0], [w, d], [x2, d], [x2, d - nd], [x1, d - nd], [x1, d], [0, d]], float)
    # two opposite corners cut out (8 walls)
    a, b = rng.uniform(0.8, 1.4), rng.uniform(0.8, 1.4)
    c, e = rng.uniform(0.8, 1.4), rng.uniform(0.8, 1.4)
    return np.array([[a, 0], [w, 0], [w, d - b], [w - c, d - b], [w - c, d], [0, d], [0, e], [a, e]], float)


def _plan_general(rng: np.random.Generator) -> np.ndarray:
    r = rng.random()
    w, d = rng.uniform(3.2, 7.0), rng.uniform(3.0, 6.0)
    if r < 0.35:  # rectangle with 1-3 chamfered corners (5-7 walls)
        pts = [[0, 0], [w, 0], [w, d], [0, d]]
        out = []
        cut = set(rng.choice(4, size=int(rng.integers(1, 4)), replace=False).tolist())
        for i, p in enumerate(pts):
            if i in cut:
                prev, nxt = np.array(pts[i - 1], float), np.array(pts[(i + 1) % 4], float)
                p = np.array(p, float)
                a, b = rng.uniform(0.6, 1.5), rng.uniform(0.6, 1.5)
                out += [p + (prev - p) / np.linalg.norm(prev - p) * a, p + (nxt - p) / np.linalg.norm(nxt - p) * b]
            else:
                out.append(np.array(p, float))
        return np.array(out)
    if r < 0.6:  # trapezoid / skewed quadrilateral (4 walls, none or two parallel)
        s1, s2 = rng.uniform(-0.3, 0.3, size=2) * d
        return np.array([[0, 0], [w, 0], [w + s1, d], [s2, d]], float)
    # random convex polygon with 5-8 walls
    for _ in range(100):
        n = int(rng.integers(5, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        pts = np.stack([np.cos(ang) * w / 2, np.sin(ang) * d / 2], -1) * rng.uniform(0.9, 1.1, (n, 1))
        e = np.roll(pts, -1, axis=0) - pts
        if np.linalg.norm(e, axis=1).min() < 0.9 or not _is_convex(pts):
            continue
        return pts - pts.min(axis=0)
    return np.array([[0, 0], [w, 0], [w * 0.8, d], [0, d * 0.9]], float)


def _is_manhattan(poly: np.ndarray) -> bool:
    e = np.roll(poly, -1, axis=0) - poly
    e = e / np.linalg.norm(e, axis=1, keepdims=True)
    ang = np.arctan2(e[:, 1], e[:, 0]) - np.arctan2(e[0, 1], e[0, 0])
    return bool(np.all(np.abs(np.sin(2 * ang)) < 1e-6))


# --------------------------------------------------------------------------------------------------
# builder
# --------------------------------------------------------------------------------------------------


def _frame_for(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Texture axes (u, v) of a plane: v is 'up along the surface' for walls, world y for horizontal planes."""
    up = np.array([0.0, 0.0, 1.0])
    u = np.cross(up, normal)
    if np.linalg.norm(u) < 1e-6:
        u = np.array([1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    v /= np.linalg.norm(v)
    if v[2] < -1e-9:
        u, v = -u, -v
    return u, v


class _Builder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.surfaces: list[Surface] = []
        self.next_id = 1

    def plane(self, kind: str, obj: str, verts: np.ndarray, tris: np.ndarray, material: Material,
              viewer: np.ndarray, axes: tuple[np.ndarray, np.ndarray] | None = None, emission: float = 0.0) -> None:
        """Add a planar face; ``viewer`` is a point on the side it is seen from (orients the normal)."""
        verts = np.asarray(verts, float)
        n = np.cross(verts[1] - verts[0], verts[2] - verts[0])
        n /= np.linalg.norm(n)
        if np.dot(n, verts[0] - viewer) < 0:  # point from the viewer's side into the surface
            n = -n
        offset = float(np.dot(n, verts.mean(axis=0)))
        u, v = axes if axes is not None else _frame_for(n)
        self.surfaces.append(Surface(
            plane_id=self.next_id, kind=kind, obj=obj, vertices=verts, triangles=np.asarray(tris, np.int32),
            material=material, normal=n, offset=offset, origin=verts[0].copy(), axis_u=u, axis_v=v,
            emission=float(emission)))
        self.next_id += 1

    def quad(self, kind, obj, p0, du, dv, material, viewer, axes=None, emission: float = 0.0) -> None:
        p0, du, dv = (np.asarray(x, float) for x in (p0, du, dv))
        verts = np.stack([p0, p0 + du, p0 + du + dv, p0 + dv])
        self.plane(kind, obj, verts, [[0, 1, 2], [0, 2, 3]], material, viewer, axes, emission)

    def curved(self, kind, obj, verts, tris, vnormals, material, center_xy, radius) -> None:
        self.surfaces.append(Surface(
            plane_id=0, kind=kind, obj=obj, vertices=np.asarray(verts, float), triangles=np.asarray(tris, np.int32),
            material=material, normal=np.zeros(3), offset=0.0, origin=np.array([center_xy[0], center_xy[1], 0.0]),
            axis_u=np.zeros(3), axis_v=np.zeros(3), vertex_normals=np.asarray(vnormals, float), radius=radius))

    def box(self, kind, obj, center_xy, yaw, lo, hi, material, skip=()) -> None:
        """An oriented box (local [lo, hi] in x, y, z; yaw about z) as up to 6 planar faces, no bottom on the
        floor. ``skip`` names faces not to emit ('back' = -y, 'front' = +y, 'left', 'right', 'top', 'bottom')."""
        c, s = math.cos(yaw), math.sin(yaw)
        ex, ey, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
        o = np.array([center_xy[0], center_xy[1], 0.0])

        def P(x, y, z):
            return o + x * ex + y * ey + z * ez

        (x0, y0, z0), (x1, y1, z1) = lo, hi
        mid = P((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2)
        faces = {
            "top": (P(x0, y0, z1), (x1 - x0) * ex, (y1 - y0) * ey, (ex, ey)),
            "bottom": (P(x0, y0, z0), (x1 - x0) * ex, (y1 - y0) * ey, (ex, ey)),
            "front": (P(x0, y1, z0), (x1 - x0) * ex, (z1 - z0) * ez, (ex, ez)),
            "back": (P(x0, y0, z0), (x1 - x0) * ex, (z1 - z0) * ez, (ex, ez)),
            "left": (P(x0, y0, z0), (y1 - y0) * ey, (z1 - z0) * ez, (ey, ez)),
            "right": (P(x1, y0, z0), (y1 - y0) * ey, (z1 - z0) * ez, (ey, ez)),
        }
        for name, (p0, du, dv, axes) in faces.items():
            if name in skip or (name == "bottom" and z0 < 1e-6):
                continue
            # the viewer is outside the box: reflect the box centre through the face
            face_c = p0 + du / 2 + dv / 2
            self.quad(kind, obj, p0, du, dv, material, viewer=2 * face_c - mid, axes=axes)


def _footprint(center, yaw, lo, hi) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    pts = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    return pts @ R.T + np.asarray(center)


def _sphere_mesh(n_az: int = 24, n_el: int = 14):
    """Unit UV sphere: vertices ``[V, 3]`` and triangles."""
    el = np.linspace(0, np.pi, n_el + 1)
    az = np.linspace(0, 2 * np.pi, n_az, endpoint=False)
    E, A = np.meshgrid(el[1:-1], az, indexing="ij")
    ring = np.stack([np.sin(E) * np.cos(A), np.sin(E) * np.sin(A), np.cos(E)], -1).reshape(-1, 3)
    V = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]])
    tris = []
    idx = lambda r, a: 1 + r * n_az + (a % n_az)
    for a in range(n_az):
        tris.append([0, idx(0, a), idx(0, a + 1)])
        last = len(V) - 1
        tris.append([last, idx(n_el - 2, a + 1), idx(n_el - 2, a)])
        for r in range(n_el - 2):
            tris += [[idx(r, a), idx(r + 1, a), idx(r + 1, a + 1)], [idx(r, a), idx(r + 1, a + 1), idx(r, a + 1)]]
    return V, np.array(tris, np.int32)


def _vertex_normals(V: np.ndarray, T: np.ndarray) -> np.ndarray:
    fn = np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]])
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, T[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


# furniture recipes: (kind, against_wall probability, size ranges) -> boxes in local coords (back at y = -d/2)
_FURNITURE = ("table", "desk", "cabinet", "shelf", "bed", "sofa", "crate")


def _furniture_boxes(rng: np.random.Generator, kind: str):
    """(width, depth, height, [(part kind, lo, hi, material key), ...]) of one piece, in local coordinates."""
    u = rng.uniform
    if kind in ("table", "desk"):
        w, d, h = (u(0.8, 1.8), u(0.6, 1.0), u(0.7, 0.78)) if kind == "table" else (u(1.0, 1.6), u(0.5, 0.7),
                                                                                     u(0.72, 0.76))
        t, leg = u(0.03, 0.05), u(0.04, 0.07)
        parts = [("top", (-w / 2, -d / 2, h - t), (w / 2, d / 2, h), "a")]
        for sx in (-1, 1):
            for sy in (-1, 1):
                x = sx * (w / 2 - 0.03 - leg / 2)
                y = sy * (d / 2 - 0.03 - leg / 2)
                parts.append(("leg", (x - leg / 2, y - leg / 2, 0), (x + leg / 2, y + leg / 2, h - t), "b"))
        if kind == "desk" and rng.random() < 0.6:  # drawer block under one side
            bw = u(0.35, 0.45)
            parts.append(("drawers", (w / 2 - 0.03 - bw, -d / 2 + 0.02, 0), (w / 2 - 0.03, d / 2 - 0.04, h - t), "a"))
        return w, d, h, parts
    if kind == "cabinet":
        w, d, h = u(0.4, 1.2), u(0.35, 0.6), u(0.5, 2.0)
        parts = [("body", (-w / 2, -d / 2, 0.0), (w / 2, d / 2, h), "a")]
        if rng.random() < 0.6:  # door fronts, 1-2 cm proud of the body
            n = 1 if w < 0.6 else 2
            g, pr = 0.004, u(0.01, 0.02)
            for k in range(n):
                x0 = -w / 2 + k * w / n + g
                parts.append(("door", (x0, d / 2, 0.08), (x0 + w / n - 2 * g, d / 2 + pr, h - 0.04), "b"))
        return w, d + 0.02, h, parts
    if kind == "shelf":
        w, d, h = u(0.6, 1.2), u(0.28, 0.4), u(1.0, 2.0)
        t = u(0.018, 0.03)
        parts = [("side", (-w / 2, -d / 2, 0), (-w / 2 + t, d / 2, h), "a"),
                 ("side", (w / 2 - t, -d / 2, 0), (w / 2, d / 2, h), "a"),
                 ("back", (-w / 2 + t, -d / 2, 0), (w / 2 - t, -d / 2 + 0.01, h), "a")]
        n = int(rng.integers(3, 6))
        for k in range(n):
            z = 0.05 + k * (h - 0.05 - t) / (n - 1)
            parts.append(("board", (-w / 2 + t, -d / 2 + 0.01, z), (w / 2 - t, d / 2, z + t), "a"))
        return w, d, h, parts
    if kind == "bed":
        w, L = u(1.0, 1.8), u(1.9, 2.1)
        hb, hm = u(0.25, 0.35), u(0.15, 0.25)
        th, hh = u(0.05, 0.08), u(0.8, 1.1)
        parts = [("frame", (-w / 2, -L / 2 + th, 0), (w / 2, L / 2, hb), "a"),
                 ("mattress", (-w / 2 + 0.03, -L / 2 + th + 0.02, hb), (w / 2 - 0.03, L / 2 - 0.03, hb + hm), "c"),
                 ("headboard", (-w / 2, -L / 2, 0), (w / 2, -L / 2 + th, hh), "a")]
        return w, L, hh, parts
    if kind == "sofa":
        w, d = u(1.4, 2.2), u(0.8, 0.95)
        hs, hback, arm, ha = u(0.4, 0.45), u(0.75, 0.85), u(0.15, 0.2), u(0.55, 0.65)
        parts = [("seat", (-w / 2 + arm, -d / 2 + 0.2, 0), (w / 2 - arm, d / 2, hs), "c"),
                 ("back", (-w / 2 + arm, -d / 2, 0), (w / 2 - arm, -d / 2 + 0.2, hback), "c"),
                 ("arm", (-w / 2, -d / 2, 0), (-w / 2 + arm, d / 2, ha), "c"),
                 ("arm", (w / 2 - arm, -d / 2, 0), (w / 2, d / 2, ha), "c")]
        return w, d, hback, parts
    s = u(0.3, 0.6)  # crate / box
    return s, s * u(0.7, 1.0), s * u(0.6, 1.0), [("box", (-s / 2, -s / 2, 0), (s / 2, s / 2, s), "a")]


@dataclass
class _RoomDraft:
    """A room while :func:`make_room` builds it: its steps add surfaces and obstacles here, in a fixed order (the
    order of their random draws is the room of a seed)."""

    rng: np.random.Generator
    builder: _Builder
    poly: np.ndarray  # [P, 2] CCW floor plan, world
    height: float  # of the flat ceiling
    convex: bool
    edges: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]] = field(default_factory=list)  # (a, e, m, L)
    slope: tuple | None = None
    used_edges: set[int] = field(default_factory=set)  # walls holding the slope or the step
    obstacles: list[Obstacle] = field(default_factory=list)  # the step's platform
    wall_items: dict[int, list[tuple[float, float, float, float]]] = field(default_factory=dict)  # (t0, t1, z0, z1)
    door_zones: list[Obstacle] = field(default_factory=list)  # kept clear for the doors' swing
    placed: list[Obstacle] = field(default_factory=list)  # furniture footprints
    tops: list[tuple[np.ndarray, float]] = field(default_factory=list)  # (footprint of a horizontal top, height)
    furniture: int = 0
    curved: int = 0

    @property
    def inner(self) -> np.ndarray:
        """A point inside the room (floor and ceiling are seen from it)."""
        centroid = self.poly.mean(axis=0)
        return np.array([centroid[0], centroid[1], 1.2])

    @property
    def big(self) -> float:
        """Longer than the room in any direction (slopes and steps span past the walls)."""
        return float(np.linalg.norm((self.poly.max(axis=0) + 0.5) - (self.poly.min(axis=0) - 0.5)))


def _floor_plan(rng: np.random.Generator) -> np.ndarray:
    """A CCW floor polygon ``[P, 2]``, general (35%) or Manhattan, turned by a random yaw and shifted: world axes
    are not the walls' axes."""
    poly = _plan_general(rng) if rng.random() < 0.35 else _plan_manhattan(rng)
    if _polygon_area(poly) < 0:
        poly = poly[::-1].copy()
    yaw0 = rng.uniform(-np.pi, np.pi)
    R2 = np.array([[math.cos(yaw0), -math.sin(yaw0)], [math.sin(yaw0), math.cos(yaw0)]])
    return (poly - poly.mean(axis=0)) @ R2.T + rng.uniform(-1, 1, 2)


def _add_walls(d: _RoomDraft) -> None:
    """One quad per floor-plan edge (an accent wall now and then), recording each edge as ``(a, e, m, L)``."""
    rng, poly, n_walls = d.rng, d.poly, len(d.poly)
    wall_mat = sample_material(rng, "wall")
    for i in range(n_walls):
        a, b = poly[i], poly[(i + 1) % n_walls]
        e = b - a
        L = float(np.linalg.norm(e))
        e = e / L
        m = np.array([-e[1], e[0]])  # inward normal (interior on the left of a CCW edge)
        d.edges.append((a, e, m, L))
        mat = wall_mat if rng.random() < 0.75 else sample_material(rng, "wall")  # an accent wall now and then
        viewer = np.array([*(a + e * L / 2 + m * 0.5), 1.0])
        d.builder.quad("wall", "room", [a[0], a[1], 0.0], [e[0] * L, e[1] * L, 0.0], [0, 0, d.height], mat, viewer)
    d.wall_items.update({i: [] for i in range(n_walls)})


def _add_floor_and_ceiling(d: _RoomDraft) -> None:
    n_walls = len(d.poly)
    tris = mapbox_earcut.triangulate_float64(d.poly, np.array([n_walls], np.uint32)).reshape(-1, 3)
    floor_v = np.concatenate([d.poly, np.zeros((n_walls, 1))], axis=1)
    d.builder.plane("floor", "room", floor_v, tris, sample_material(d.rng, "floor"), d.inner,
                    axes=(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))
    ceil_v = np.concatenate([d.poly, np.full((n_walls, 1), d.height)], axis=1)
    d.builder.plane("ceiling", "room", ceil_v, tris, sample_material(d.rng, "ceiling"), d.inner,
                    axes=(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))


def _add_slope(d: _RoomDraft) -> None:
    """Sometimes (convex rooms, 25%) a sloped ceiling part along one wall."""
    rng, H = d.rng, d.height
    if not (d.convex and rng.random() < 0.25):
        return
    i = int(rng.integers(len(d.poly)))
    a, e, m, L = d.edges[i]
    h_low = rng.uniform(2.15, max(2.2, H - 0.3))
    rise = math.tan(math.radians(rng.uniform(20, 40)))
    w = (H - h_low) / rise
    if w >= 0.45 * float(np.ptp((d.poly - a) @ m)):
        return
    d.slope = (a.copy(), m.copy(), float(h_low), float(rise))
    d.used_edges.add(i)
    # spans the whole room along the wall: the parts outside a convex room or above the flat ceiling
    # are hidden behind walls / ceiling, so the visible slope is exactly the plane clipped by the room
    big = d.big
    s0, s1 = -0.05, w + 0.3
    p0 = np.array([*(a - e * big + m * s0), h_low + s0 * rise])
    du = np.array([*(e * 3 * big), 0.0])
    dv = np.array([*(m * (s1 - s0)), (s1 - s0) * rise])
    axis_v = dv / np.linalg.norm(dv)
    d.builder.quad("slope", "room", p0, du, dv, sample_material(rng, "ceiling"), d.inner,
                   axes=(np.array([e[0], e[1], 0.0]), axis_v))


def _add_step(d: _RoomDraft) -> None:
    """Sometimes (convex rooms, 20%) a raised step / platform along a wall the slope does not use."""
    rng, n_walls = d.rng, len(d.poly)
    if not (d.convex and rng.random() < 0.2):
        return
    cand = [k for k in range(n_walls) if k not in d.used_edges] or list(range(n_walls))
    i = int(rng.choice(cand))
    a, e, m, L = d.edges[i]
    depth = rng.uniform(0.6, 1.4)
    hs = rng.uniform(0.12, 0.3)
    if depth >= 0.35 * float(np.ptp((d.poly - a) @ m)):
        return
    d.used_edges.add(i)
    mat = sample_material(rng, "floor")
    big = d.big
    e3, m3 = np.array([e[0], e[1], 0.0]), np.array([m[0], m[1], 0.0])
    base = np.array([a[0], a[1], 0.0]) - e3 * big
    d.builder.quad("step", "room", base - 0.05 * m3 + [0, 0, hs], e3 * 3 * big, m3 * (depth + 0.05), mat,
                   np.array([*(a + m * depth / 2), 1.5]), axes=(e3, m3))
    d.builder.quad("step", "room", base + depth * m3, e3 * 3 * big, [0, 0, hs], mat,
                   np.array([*(a + m * (depth + 1.0)), hs / 2]), axes=(e3, np.array([0, 0, 1.0])))
    strip = np.array([a - e * big - m * 0.1, a + e * big * 2 - m * 0.1, a + e * big * 2 + m * depth,
                      a - e * big + m * depth])
    d.obstacles.append(Obstacle(strip, top=np.inf))  # cameras and furniture stay off the platform


def _footprint_ok(d: _RoomDraft, fp: np.ndarray, top: float, others: list[Obstacle], gap: float = 0.05) -> bool:
    """Whether a convex footprint ``fp`` up to ``top`` fits: inside the room, below the ceiling, clear of others."""
    if not np.all(point_in_polygon(fp, d.poly)):
        return False
    if np.any(point_in_polygon(d.poly, fp)):  # a reflex corner of the room inside the footprint
        return False
    if top > float(np.min(_room_ceiling(fp, d.height, d.slope))) - 0.1:
        return False
    return not any(_convex_overlap(fp, o.polygon, gap) for o in others)


def _place_on_wall(d: _RoomDraft, kind, width, z0, z1, proud, material, blockers=(), tries=20,
                   emission=0.0) -> bool:
    """A flat item (door, picture, board, window) ``proud`` metres in front of a wall (drawn by length), clear of
    the other items of that wall and of anything standing in front of it higher than its lower edge."""
    rng = d.rng
    lengths = np.array([ed[3] for ed in d.edges])
    for _ in range(tries):
        i = int(rng.choice(len(d.poly), p=lengths / sum(ed[3] for ed in d.edges)))
        a, e, m, L = d.edges[i]
        if L < width + 0.3:
            continue
        t0 = rng.uniform(0.15, L - width - 0.15)
        if any(t0 < b1 + 0.1 and b0 < t0 + width + 0.1 and z0 < c1 + 0.1 and c0 < z1 + 0.1
               for b0, b1, c0, c1 in d.wall_items[i]):
            continue
        seg = np.array([a + e * t0 + m * (proud + 0.02), a + e * (t0 + width) + m * (proud + 0.02)])
        if z1 > float(np.min(_room_ceiling(seg, d.height, d.slope))) - 0.05:
            continue
        # nothing may stand in front of the item higher than its lower edge
        if any(convex_signed_distance(seg, o.polygon).min() < 0.05 and o.top > z0
               for o in list(d.obstacles) + list(blockers)):
            continue
        d.wall_items[i].append((t0, t0 + width, z0, z1))
        p0 = np.array([*(a + e * t0 + m * proud), z0])
        viewer = np.array([*(a + e * (t0 + width / 2) + m * 1.0), (z0 + z1) / 2])
        name = f"{kind}_{sum(len(v) for v in d.wall_items.values()) - 1}"
        d.builder.quad(kind, name, p0, [*(e * width), 0.0], [0.0, 0.0, z1 - z0], material, viewer,
                       axes=(np.array([e[0], e[1], 0.0]), np.array([0, 0, 1.0])), emission=emission)
        if kind == "door":
            zone = np.array([a + e * t0, a + e * (t0 + width), a + e * (t0 + width) + m * 0.9, a + e * t0 + m * 0.9])
            d.door_zones.append(Obstacle(zone, top=0.0))
        return True
    return False


def _add_doors(d: _RoomDraft) -> None:
    """1-2 doors, placed first so furniture keeps their swing area clear."""
    rng = d.rng
    for _ in range(int(rng.integers(1, 3))):
        _place_on_wall(d, "door", rng.uniform(0.8, 1.0), 0.0, rng.uniform(2.0, 2.1), rng.uniform(0.01, 0.05),
                       sample_material(rng, "door"))


def _furniture_pose(d: _RoomDraft, w: float, d_depth: float, against: bool):
    """``(centre [2], yaw)`` of a piece ``w x d_depth``: its back to a wall (drawn by length), or anywhere facing
    a wall; None when the drawn wall is too short."""
    rng, n_walls = d.rng, len(d.poly)
    if against:
        lengths = np.array([ed[3] for ed in d.edges])
        i = int(rng.choice(n_walls, p=lengths / lengths.sum()))
        a, e, m, L = d.edges[i]
        if L < w + 0.1:
            return None
        t = rng.uniform(w / 2 + 0.05, L - w / 2 - 0.05)
        center = a + e * t + m * (d_depth / 2 + 0.02)
        return center, math.atan2(m[1], m[0]) - math.pi / 2  # local +y (front) faces into the room
    center = rng.uniform(d.poly.min(axis=0) + 0.5, d.poly.max(axis=0) - 0.5)
    a, e, m, L = d.edges[int(rng.integers(n_walls))]
    return center, math.atan2(m[1], m[0]) - math.pi / 2 + (rng.uniform(-0.4, 0.4) if rng.random() < 0.5 else 0)


def _add_furniture_piece(d: _RoomDraft, kind: str) -> None:
    """One box piece of ``kind``, tried at 25 poses; its horizontal tops become supports for objects."""
    rng = d.rng
    w, dp, h, parts = _furniture_boxes(rng, kind)
    against = rng.random() < (0.3 if kind in ("table", "crate") else 0.9)
    mats = {"a": sample_material(rng, "furniture"), "b": sample_material(rng, "furniture"),
            "c": sample_material(rng, "fabric")}
    if rng.random() < 0.5:
        mats["b"] = mats["a"]
    for _try in range(25):
        pose = _furniture_pose(d, w, dp, against)
        if pose is None:
            continue
        center, yaw = pose
        fp = _footprint(center, yaw, (-w / 2, -dp / 2), (w / 2, dp / 2))
        if not _footprint_ok(d, fp, h, d.obstacles + d.placed + d.door_zones):
            continue
        name = f"{kind}_{d.furniture}"
        d.furniture += 1
        for part, lo, hi, mk in parts:
            skip = ("back",) if against and lo[1] <= -dp / 2 + 1e-9 else ()
            d.builder.box(kind, name, center, yaw, lo, hi, mats[mk], skip=skip)
            if part in ("top", "body", "drawers", "box") and hi[2] - lo[2] < 1.3:
                d.tops.append((_footprint(center, yaw, lo[:2], hi[:2]), hi[2]))
        d.placed.append(Obstacle(fp, top=h))
        return


def _add_furniture(d: _RoomDraft, min_furniture: int, max_furniture: int) -> None:
    """``min_furniture``-``max_furniture`` pieces; after that many attempts (a crowded room) only small pieces are
    tried, to reach the minimum count."""
    rng = d.rng
    n_furn = int(rng.integers(min_furniture, max_furniture + 1))
    for attempt in range(n_furn + 8):
        if d.furniture >= n_furn or (attempt >= n_furn and d.furniture >= min_furniture):
            break
        kind = str(rng.choice(_FURNITURE, p=[0.17, 0.12, 0.2, 0.17, 0.12, 0.1, 0.12])) if attempt < n_furn \
            else str(rng.choice(["crate", "cabinet"]))
        _add_furniture_piece(d, kind)


def _add_wall_decor(d: _RoomDraft, blockers: list[Obstacle]) -> None:
    """Pictures, sometimes a board, and windows (bright, nearly textureless panes) above whatever stands in
    front of the walls."""
    rng = d.rng
    for _ in range(int(rng.integers(1, 5))):
        wdt = rng.uniform(0.3, 1.2)
        hgt = wdt * rng.uniform(0.6, 1.4)
        zc = rng.uniform(1.3, 1.7)
        _place_on_wall(d, "picture", wdt, zc - hgt / 2, zc + hgt / 2, rng.uniform(0.01, 0.04),
                       sample_material(rng, "picture"), blockers=blockers)
    if rng.random() < 0.5:
        wdt = rng.uniform(1.0, 2.0)
        z0 = rng.uniform(0.8, 1.0)
        _place_on_wall(d, "board", wdt, z0, z0 + rng.uniform(0.8, 1.2), rng.uniform(0.01, 0.03),
                       sample_material(rng, "board"), blockers=blockers)
    for _ in range(int(rng.choice(3, p=[0.3, 0.5, 0.2]))):
        sill = rng.uniform(0.8, 1.1)
        _place_on_wall(d, "window", rng.uniform(0.7, 1.6), sill, min(sill + rng.uniform(0.9, 1.3), d.height - 0.2),
                       rng.uniform(0.01, 0.03), sample_material(rng, "window"), blockers=blockers,
                       emission=float(rng.uniform(1.0, 2.5)))


def _add_baseboards(d: _RoomDraft) -> None:
    """Half the rooms: skirting boards along the walls, interrupted by doors."""
    rng = d.rng
    if rng.random() >= 0.5:
        return
    mat = sample_material(rng, "board")
    hb, proud = rng.uniform(0.06, 0.12), rng.uniform(0.01, 0.02)
    for i, (a, e, m, L) in enumerate(d.edges):
        cuts = sorted((b0, b1) for b0, b1, c0, _ in d.wall_items[i] if c0 < hb)
        t = 0.0
        for b0, b1 in cuts + [(L, L)]:
            if b0 - t > 0.2:
                d.builder.quad("baseboard", f"baseboard_{i}", [*(a + e * t + m * proud), 0.0], [*(e * (b0 - t)), 0.0],
                               [0.0, 0.0, hb], mat, np.array([*(a + e * (t + b0) / 2 + m), hb / 2]),
                               axes=(np.array([e[0], e[1], 0.0]), np.array([0, 0, 1.0])))
            t = max(t, b1)


def _add_cylinder(d: _RoomDraft, name: str, c: np.ndarray, r: float, z_base: float, height: float, mat) -> None:
    """A vertical cylinder (curved side) with a planar cap."""
    n_az = 32
    az = np.linspace(0, 2 * np.pi, n_az, endpoint=False)
    ring = np.stack([np.cos(az) * r + c[0], np.sin(az) * r + c[1]], -1)
    V = np.concatenate([np.c_[ring, np.full(n_az, z_base)], np.c_[ring, np.full(n_az, z_base + height)]])
    T = [[k, (k + 1) % n_az, n_az + (k + 1) % n_az] for k in range(n_az)]
    T += [[k, n_az + (k + 1) % n_az, n_az + k] for k in range(n_az)]
    vn = np.c_[np.cos(az), np.sin(az), np.zeros(n_az)]
    d.builder.curved("cylinder", name, V, T, np.concatenate([vn, vn]), mat, c, r)
    cap = np.c_[ring, np.full(n_az, z_base + height)]
    d.builder.plane("cap", name, cap, [[0, k, k + 1] for k in range(1, n_az - 1)], mat,
                    np.array([c[0], c[1], z_base + height + 1.0]), axes=(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))


def _add_round_object(d: _RoomDraft, shape: str, name: str, c: np.ndarray, r: float, z_base: float, mat) -> None:
    """A sphere, or a blob (a sphere with low-frequency radial bumps), resting at ``z_base``."""
    rng = d.rng
    V, T = _sphere_mesh()
    if shape == "blob":
        k = rng.normal(size=(4, 3))
        ph = rng.uniform(0, 2 * np.pi, 4)
        bump = sum(np.sin(V @ k[j] * 1.5 + ph[j]) for j in range(4)) / 4
        V = V * (1 + rng.uniform(0.15, 0.3) * bump)[:, None] * np.array([1.0, rng.uniform(0.7, 1.3), 1])
    V = V * r
    V = V + np.array([c[0], c[1], z_base - V[:, 2].min()])
    d.builder.curved(shape, name, V, T, _vertex_normals(V, T), mat, c, r)


def _add_curved_object(d: _RoomDraft, shape: str, obstacles: list[Obstacle]) -> None:
    """One curved object of ``shape`` on the floor or on a furniture top, tried at 25 places; its footprint is
    appended to ``obstacles``."""
    rng = d.rng
    for _try in range(25):
        on_top = d.tops and rng.random() < 0.5
        r = rng.uniform(0.06, 0.18) if on_top else rng.uniform(0.1, 0.35)
        if on_top:
            fp_top, z_base = d.tops[int(rng.integers(len(d.tops)))]
            lo, hi = fp_top.min(axis=0), fp_top.max(axis=0)
            c = rng.uniform(lo, hi)
            if convex_signed_distance(c[None], fp_top)[0] > -r:
                continue
        else:
            z_base = 0.0
            c = rng.uniform(d.poly.min(axis=0), d.poly.max(axis=0))
        fp = np.array([c + [-r, -r], c + [r, -r], c + [r, r], c + [-r, r]])
        height = 2 * r if shape != "cylinder" else rng.uniform(0.2, 0.5 if on_top else 1.1)
        if not on_top and not _footprint_ok(d, fp, height, obstacles + d.door_zones, gap=0.03):
            continue
        if z_base + height > float(np.min(_room_ceiling(fp, d.height, d.slope))) - 0.2:
            continue
        mat = sample_material(rng, "object")
        name = f"{shape}_{d.curved}"
        d.curved += 1
        if shape == "cylinder":
            _add_cylinder(d, name, c, r, z_base, height, mat)
        else:
            _add_round_object(d, shape, name, c, r, z_base, mat)
        obstacles.append(Obstacle(fp, top=z_base + height))
        return


def _add_curved_objects(d: _RoomDraft, obstacles: list[Obstacle], max_curved: int) -> None:
    """1-``max_curved`` curved, non-planar objects (spheres, cylinders, blobs)."""
    rng = d.rng
    n_curved = int(rng.integers(1, max_curved + 1))
    for attempt in range(n_curved + 4):
        if d.curved >= n_curved or (attempt >= n_curved and d.curved >= 1):
            break
        _add_curved_object(d, str(rng.choice(["sphere", "cylinder", "blob"])), obstacles)


def _lights(d: _RoomDraft) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(positions [L, 3], rgb [L, 3], ambient [3])``: 1-3 point lights near the ceiling, inside the room."""
    rng, poly = d.rng, d.poly
    n_lights = int(rng.integers(1, 4))
    lights, rgbs = [], []
    while len(lights) < n_lights:
        p = rng.uniform(poly.min(axis=0), poly.max(axis=0))
        if not (point_in_polygon(p[None], poly)[0] and polygon_edge_distance(p[None], poly)[0] > 0.4):
            continue
        z = float(_room_ceiling(p[None], d.height, d.slope)[0]) - rng.uniform(0.15, 0.5)
        lights.append([p[0], p[1], z])
        warm = rng.uniform(0, 1)
        tint = np.array([1.0, 0.86, 0.68]) * warm + np.array([0.9, 0.95, 1.0]) * (1 - warm)
        rgbs.append(tint * rng.uniform(1.5, 4.0) / n_lights)
    rgbs = np.array(rgbs)
    ambient = rgbs.mean(axis=0) * rng.uniform(0.08, 0.3) * (0.9 + 0.2 * rng.random(3))
    return np.array(lights), rgbs, ambient


def make_room(seed: int, *, max_furniture: int = 10, min_furniture: int = 2, max_curved: int = 4) -> Room:
    """Build the room of ``seed`` (deterministic: the same seed gives the same room, bit for bit).

    4-8 walls (about 35% of rooms non-Manhattan), floor, ceiling, sometimes a sloped ceiling part or a step
    (convex rooms only, so hidden overhangs stay hidden), 2-10 furniture pieces, doors, pictures and boards
    1-5 cm proud of the walls, 1-4 curved objects, 1-3 point lights.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    builder = _Builder(rng)
    poly = _floor_plan(rng)
    manhattan = _is_manhattan(poly)
    d = _RoomDraft(rng=rng, builder=builder, poly=poly, convex=_is_convex(poly), height=rng.uniform(2.4, 3.2))
    _add_walls(d)
    _add_floor_and_ceiling(d)
    _add_slope(d)
    _add_step(d)
    _add_doors(d)
    _add_furniture(d, min_furniture, max_furniture)
    obstacles = d.obstacles + d.placed  # what stands in the room; the curved objects join it
    _add_wall_decor(d, blockers=obstacles)
    _add_baseboards(d)
    _add_curved_objects(d, obstacles, max_curved)
    lights, rgbs, ambient = _lights(d)
    return Room(seed=int(seed), surfaces=tuple(builder.surfaces), floor_polygon=poly, height=float(d.height),
                obstacles=tuple(obstacles), lights=lights, light_rgb=rgbs, ambient=ambient,
                manhattan=manhattan, slope=d.slope,
                info={"walls": len(poly), "convex": d.convex, "furniture": d.furniture, "curved": d.curved,
                      "slope": d.slope is not None, "step": any(s.kind == "step" for s in builder.surfaces)})


def _room_ceiling(xy: np.ndarray, H: float, slope) -> np.ndarray:
    h = np.full(len(xy), H)
    if slope is not None:
        p, m, h_low, rise = slope
        h = np.minimum(h, h_low + np.maximum((xy - p) @ m, 0.0) * rise)
    return h

