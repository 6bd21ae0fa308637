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


def make_room(seed: int, *, max_furniture: int = 10, min_furniture: int = 2, max_curved: int = 4) -> Room:
    """Build the room of ``seed`` (deterministic: the same seed gives the same room, bit for bit).

    4-8 walls (about 35% of rooms non-Manhattan), floor, ceiling, sometimes a sloped ceiling part or a step
    (convex rooms only, so hidden overhangs stay hidden), 2-10 furniture pieces, doors, pictures and boards
    1-5 cm proud of the walls, 1-4 curved objects, 1-3 point lights.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    B = _Builder(rng)
    poly = _plan_general(rng) if rng.random() < 0.35 else _plan_manhattan(rng)
    if _polygon_area(poly) < 0:
        poly = poly[::-1].copy()
    # random world yaw and shift: world axes are not the walls' axes
    yaw0 = rng.uniform(-np.pi, np.pi)
    R2 = np.array([[math.cos(yaw0), -math.sin(yaw0)], [math.sin(yaw0), math.cos(yaw0)]])
    poly = (poly - poly.mean(axis=0)) @ R2.T + rng.uniform(-1, 1, 2)
    manhattan = _is_manhattan(poly)
    convex = _is_convex(poly)
    H = rng.uniform(2.4, 3.2)
    n_walls = len(poly)
    centroid = poly.mean(axis=0)
    inner = np.array([centroid[0], centroid[1], 1.2])
    bbox_lo, bbox_hi = poly.min(axis=0) - 0.5, poly.max(axis=0) + 0.5
    big = float(np.linalg.norm(bbox_hi - bbox_lo))

    wall_mat = sample_material(rng, "wall")
    edges = []
    for i in range(n_walls):
        a, b = poly[i], poly[(i + 1) % n_walls]
        e = b - a
        L = float(np.linalg.norm(e))
        e = e / L
        m = np.array([-e[1], e[0]])  # inward normal (interior on the left of a CCW edge)
        edges.append((a, e, m, L))
        mat = wall_mat if rng.random() < 0.75 else sample_material(rng, "wall")  # an accent wall now and then
        viewer = np.array([*(a + e * L / 2 + m * 0.5), 1.0])
        B.quad("wall", "room", [a[0], a[1], 0.0], [e[0] * L, e[1] * L, 0.0], [0, 0, H], mat, viewer)

    tris = mapbox_earcut.triangulate_float64(poly, np.array([n_walls], np.uint32)).reshape(-1, 3)
    floor_v = np.concatenate([poly, np.zeros((n_walls, 1))], axis=1)
    B.plane("floor", "room", floor_v, tris, sample_material(rng, "floor"), inner,
            axes=(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))
    ceil_v = np.concatenate([poly, np.full((n_walls, 1), H)], axis=1)
    B.plane("ceiling", "room", ceil_v, tris, sample_material(rng, "ceiling"), inner,
            axes=(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))

    obstacles: list[Obstacle] = []
    slope = None
    used_edges: set[int] = set()
    if convex and rng.random() < 0.25:  # a sloped ceiling part along one wall
        i = int(rng.integers(n_walls))
        a, e, m, L = edges[i]
        h_low = rng.uniform(2.15, max(2.2, H - 0.3))
        rise = math.tan(math.radians(rng.uniform(20, 40)))
        w = (H - h_low) / rise
        if w < 0.45 * float(np.ptp((poly - a) @ m)):
            slope = (a.copy(), m.copy(), float(h_low), float(rise))
            used_edges.add(i)
            # spans the whole room along the wall: the parts outside a convex room or above the flat ceiling
            # are hidden behind walls / ceiling, so the visible slope is exactly the plane clipped by the room
            s0, s1 = -0.05, w + 0.3
            p0 = np.array([*(a - e * big + m * s0), h_low + s0 * rise])
            du = np.array([*(e * 3 * big), 0.0])
            dv = np.array([*(m * (s1 - s0)), (s1 - s0) * rise])
            axis_v = dv / np.linalg.norm(dv)
            B.quad("slope", "room", p0, du, dv, sample_material(rng, "ceiling"), inner,
                   axes=(np.array([e[0], e[1], 0.0]), axis_v))
    if convex and rng.random() < 0.2:  # a raised step / platform along one wall
        cand = [k for k in range(n_walls) if k not in used_edges] or list(range(n_walls))
        i = int(rng.choice(cand))
        a, e, m, L = edges[i]
        depth = rng.uniform(0.6, 1.4)
        hs = rng.uniform(0.12, 0.3)
        if depth < 0.35 * float(np.ptp((poly - a) @ m)):
            used_edges.add(i)
            mat = sample_material(rng, "floor")
            e3, m3 = np.array([e[0], e[1], 0.0]), np.array([m[0], m[1], 0.0])
            base = np.array([a[0], a[1], 0.0]) - e3 * big
            B.quad("step", "room", base - 0.05 * m3 + [0, 0, hs], e3 * 3 * big, m3 * (depth + 0.05), mat,
                   np.array([*(a + m * depth / 2), 1.5]), axes=(e3, m3))
            B.quad("step", "room", base + depth * m3, e3 * 3 * big, [0, 0, hs], mat,
                   np.array([*(a + m * (depth + 1.0)), hs / 2]), axes=(e3, np.array([0, 0, 1.0])))
            strip = np.array([a - e * big - m * 0.1, a + e * big * 2 - m * 0.1, a + e * big * 2 + m * depth,
                              a - e * big + m * depth])
            obstacles.append(Obstacle(strip, top=np.inf))  # cameras and furniture stay off the platform

    def footprint_ok(fp: np.ndarray, top: float, others: list[Obstacle], gap: float = 0.05) -> bool:
        if not np.all(point_in_polygon(fp, poly)):
            return False
        if np.any(point_in_polygon(poly, fp)):  # a reflex corner of the room inside the footprint
            return False
        if top > float(np.min(_room_ceiling(fp, H, slope))) - 0.1:
            return False
        return not any(_convex_overlap(fp, o.polygon, gap) for o in others)

    # doors first, so furniture keeps their swing area clear
    wall_items: dict[int, list[tuple[float, float, float, float]]] = {i: [] for i in range(n_walls)}
    door_zones: list[Obstacle] = []

    def place_on_wall(kind, width, z0, z1, proud, material, blockers=(), tries=20, emission=0.0) -> bool:
        for _ in range(tries):
            i = int(rng.choice(n_walls, p=np.array([ed[3] for ed in edges]) / sum(ed[3] for ed in edges)))
            a, e, m, L = edges[i]
            if L < width + 0.3:
                continue
            t0 = rng.uniform(0.15, L - width - 0.15)
            if any(t0 < b1 + 0.1 and b0 < t0 + width + 0.1 and z0 < c1 + 0.1 and c0 < z1 + 0.1
                   for b0, b1, c0, c1 in wall_items[i]):
                continue
            seg = np.array([a + e * t0 + m * (proud + 0.02), a + e * (t0 + width) + m * (proud + 0.02)])
            if z1 > float(np.min(_room_ceiling(seg, H, slope))) - 0.05:
                continue
            # nothing may stand in front of the item higher than its lower edge
            if any(convex_signed_distance(seg, o.polygon).min() < 0.05 and o.top > z0
                   for o in list(obstacles) + list(blockers)):
                continue
            wall_items[i].append((t0, t0 + width, z0, z1))
            p0 = np.array([*(a + e * t0 + m * proud), z0])
            viewer = np.array([*(a + e * (t0 + width / 2) + m * 1.0), (z0 + z1) / 2])
            name = f"{kind}_{sum(len(v) for v in wall_items.values()) - 1}"
            B.quad(kind, name, p0, [*(e * width), 0.0], [0.0, 0.0, z1 - z0], material, viewer,
                   axes=(np.array([e[0], e[1], 0.0]), np.array([0, 0, 1.0])), emission=emission)
            if kind == "door":
                zone = np.array([a + e * t0, a + e * (t0 + width), a + e * (t0 + width) + m * 0.9,
                                 a + e * t0 + m * 0.9])
                door_zones.append(Obstacle(zone, top=0.0))
            return True
        return False

    for _ in range(int(rng.integers(1, 3))):
        place_on_wall("door", rng.uniform(0.8, 1.0), 0.0, rng.uniform(2.0, 2.1), rng.uniform(0.01, 0.05),
                      sample_material(rng, "door"))

    # furniture
    n_furn = int(rng.integers(min_furniture, max_furniture + 1))
    placed: list[Obstacle] = []
    tops: list[tuple[np.ndarray, float]] = []  # (footprint of a horizontal top, height): supports for objects
    count = 0
    for attempt in range(n_furn + 8):
        if count >= n_furn or (attempt >= n_furn and count >= min_furniture):
            break
        # after n_furn attempts (crowded room) only small pieces are tried, to reach the minimum count
        kind = str(rng.choice(_FURNITURE, p=[0.17, 0.12, 0.2, 0.17, 0.12, 0.1, 0.12])) if attempt < n_furn \
            else str(rng.choice(["crate", "cabinet"]))
        w, d, h, parts = _furniture_boxes(rng, kind)
        against = rng.random() < (0.3 if kind in ("table", "crate") else 0.9)
        mats = {"a": sample_material(rng, "furniture"), "b": sample_material(rng, "furniture"),
                "c": sample_material(rng, "fabric")}
        if rng.random() < 0.5:
            mats["b"] = mats["a"]
        for _try in range(25):
            if against:
                lengths = np.array([ed[3] for ed in edges])
                i = int(rng.choice(n_walls, p=lengths / lengths.sum()))
                a, e, m, L = edges[i]
                if L < w + 0.1:
                    continue
                t = rng.uniform(w / 2 + 0.05, L - w / 2 - 0.05)
                center = a + e * t + m * (d / 2 + 0.02)
                yaw = math.atan2(m[1], m[0]) - math.pi / 2  # local +y (front) faces into the room
            else:
                center = rng.uniform(poly.min(axis=0) + 0.5, poly.max(axis=0) - 0.5)
                a, e, m, L = edges[int(rng.integers(n_walls))]
                yaw = math.atan2(m[1], m[0]) - math.pi / 2 + (rng.uniform(-0.4, 0.4) if rng.random() < 0.5 else 0)
            fp = _footprint(center, yaw, (-w / 2, -d / 2), (w / 2, d / 2))
            if not footprint_ok(fp, h, obstacles + placed + door_zones):
                continue
            name = f"{kind}_{count}"
            count += 1
            for part, lo, hi, mk in parts:
                skip = ("back",) if against and lo[1] <= -d / 2 + 1e-9 else ()
                B.box(kind, name, center, yaw, lo, hi, mats[mk], skip=skip)
                if part in ("top", "body", "drawers", "box") and hi[2] - lo[2] < 1.3:
                    tops.append((_footprint(center, yaw, lo[:2], hi[:2]), hi[2]))
            placed.append(Obstacle(fp, top=h))
            break

    # pictures and boards on the walls, above whatever stands in front of them
    obstacles_all = obstacles + placed
    for _ in range(int(rng.integers(1, 5))):
        wdt = rng.uniform(0.3, 1.2)
        hgt = wdt * rng.uniform(0.6, 1.4)
        zc = rng.uniform(1.3, 1.7)
        place_on_wall("picture", wdt, zc - hgt / 2, zc + hgt / 2, rng.uniform(0.01, 0.04),
                      sample_material(rng, "picture"), blockers=obstacles_all)
    if rng.random() < 0.5:
        wdt = rng.uniform(1.0, 2.0)
        z0 = rng.uniform(0.8, 1.0)
        place_on_wall("board", wdt, z0, z0 + rng.uniform(0.8, 1.2), rng.uniform(0.01, 0.03),
                      sample_material(rng, "board"), blockers=obstacles_all)
    for _ in range(int(rng.choice(3, p=[0.3, 0.5, 0.2]))):  # windows: bright, nearly textureless panes
        sill = rng.uniform(0.8, 1.1)
        place_on_wall("window", rng.uniform(0.7, 1.6), sill, min(sill + rng.uniform(0.9, 1.3), H - 0.2),
                      rng.uniform(0.01, 0.03), sample_material(rng, "window"), blockers=obstacles_all,
                      emission=float(rng.uniform(1.0, 2.5)))
    if rng.random() < 0.5:  # skirting boards along the walls, interrupted by doors
        mat = sample_material(rng, "board")
        hb, proud = rng.uniform(0.06, 0.12), rng.uniform(0.01, 0.02)
        for i, (a, e, m, L) in enumerate(edges):
            cuts = sorted((b0, b1) for b0, b1, c0, _ in wall_items[i] if c0 < hb)
            t = 0.0
            for b0, b1 in cuts + [(L, L)]:
                if b0 - t > 0.2:
                    B.quad("baseboard", f"baseboard_{i}", [*(a + e * t + m * proud), 0.0], [*(e * (b0 - t)), 0.0],
                           [0.0, 0.0, hb], mat, np.array([*(a + e * (t + b0) / 2 + m), hb / 2]),
                           axes=(np.array([e[0], e[1], 0.0]), np.array([0, 0, 1.0])))
                t = max(t, b1)

    # curved, non-planar objects on the floor or on furniture tops
    n_curved = int(rng.integers(1, max_curved + 1))
    k_obj = 0
    for attempt in range(n_curved + 4):
        if k_obj >= n_curved or (attempt >= n_curved and k_obj >= 1):
            break
        shape = str(rng.choice(["sphere", "cylinder", "blob"]))
        for _try in range(25):
            on_top = tops and rng.random() < 0.5
            r = rng.uniform(0.06, 0.18) if on_top else rng.uniform(0.1, 0.35)
            if on_top:
                fp_top, z_base = tops[int(rng.integers(len(tops)))]
                lo, hi = fp_top.min(axis=0), fp_top.max(axis=0)
                c = rng.uniform(lo, hi)
                if convex_signed_distance(c[None], fp_top)[0] > -r:
                    continue
            else:
                z_base = 0.0
                c = rng.uniform(poly.min(axis=0), poly.max(axis=0))
            fp = np.array([c + [-r, -r], c + [r, -r], c + [r, r], c + [-r, r]])
            height = 2 * r if shape != "cylinder" else rng.uniform(0.2, 0.5 if on_top else 1.1)
            if not on_top and not footprint_ok(fp, height, obstacles_all + door_zones, gap=0.03):
                continue
            if z_base + height > float(np.min(_room_ceiling(fp, H, slope))) - 0.2:
                continue
            mat = sample_material(rng, "object")
            name = f"{shape}_{k_obj}"
            k_obj += 1
            if shape == "cylinder":
                n_az = 32
                az = np.linspace(0, 2 * np.pi, n_az, endpoint=False)
                ring = np.stack([np.cos(az) * r + c[0], np.sin(az) * r + c[1]], -1)
                V = np.concatenate([np.c_[ring, np.full(n_az, z_base)], np.c_[ring, np.full(n_az, z_base + height)]])
                T = [[k, (k + 1) % n_az, n_az + (k + 1) % n_az] for k in range(n_az)]
                T += [[k, n_az + (k + 1) % n_az, n_az + k] for k in range(n_az)]
                vn = np.c_[np.cos(az), np.sin(az), np.zeros(n_az)]
                B.curved("cylinder", name, V, T, np.concatenate([vn, vn]), mat, c, r)
                cap = np.c_[ring, np.full(n_az, z_base + height)]
                B.plane("cap", name, cap, [[0, k, k + 1] for k in range(1, n_az - 1)], mat,
                        np.array([c[0], c[1], z_base + height + 1.0]),
                        axes=(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))
            else:
                V, T = _sphere_mesh()
                if shape == "blob":  # low-frequency radial bumps
                    k = rng.normal(size=(4, 3))
                    ph = rng.uniform(0, 2 * np.pi, 4)
                    bump = sum(np.sin(V @ k[j] * 1.5 + ph[j]) for j in range(4)) / 4
                    V = V * (1 + rng.uniform(0.15, 0.3) * bump)[:, None] * np.array([1.0, rng.uniform(0.7, 1.3), 1])
                V = V * r
                V = V + np.array([c[0], c[1], z_base - V[:, 2].min()])
                B.curved(shape, name, V, T, _vertex_normals(V, T), mat, c, r)
            obstacles_all.append(Obstacle(fp, top=z_base + height))
            break

    # lights near the ceiling, inside the room
    n_lights = int(rng.integers(1, 4))
    lights, rgbs = [], []
    while len(lights) < n_lights:
        p = rng.uniform(poly.min(axis=0), poly.max(axis=0))
        if not (point_in_polygon(p[None], poly)[0] and polygon_edge_distance(p[None], poly)[0] > 0.4):
            continue
        z = float(_room_ceiling(p[None], H, slope)[0]) - rng.uniform(0.15, 0.5)
        lights.append([p[0], p[1], z])
        warm = rng.uniform(0, 1)
        tint = np.array([1.0, 0.86, 0.68]) * warm + np.array([0.9, 0.95, 1.0]) * (1 - warm)
        rgbs.append(tint * rng.uniform(1.5, 4.0) / n_lights)
    lights = np.array(lights)
    rgbs = np.array(rgbs)
    ambient = rgbs.mean(axis=0) * rng.uniform(0.08, 0.3) * (0.9 + 0.2 * rng.random(3))

    return Room(seed=int(seed), surfaces=tuple(B.surfaces), floor_polygon=poly, height=float(H),
                obstacles=tuple(obstacles_all), lights=lights, light_rgb=rgbs, ambient=ambient,
                manhattan=manhattan, slope=slope,
                info={"walls": n_walls, "convex": convex, "furniture": count, "curved": k_obj,
                      "slope": slope is not None, "step": any(s.kind == "step" for s in B.surfaces)})


def _room_ceiling(xy: np.ndarray, H: float, slope) -> np.ndarray:
    h = np.full(len(xy), H)
    if slope is not None:
        p, m, h_low, rise = slope
        h = np.minimum(h, h_low + np.maximum((xy - p) @ m, 0.0) * rise)
    return h

