"""Rooms furnished from a Sweet Home 3D catalogue (``synth/assets.py``): a room type (bedroom, living room, kitchen,
office) picks the mix; catalogue pieces at their catalogue sizes stand as people place them (beds, wardrobes,
bookcases and sofas against walls, tables with chairs around them, kitchen runs with wall cabinets above), doors
and windows from the catalogue sit in holes in the walls, and small objects (catalogue pieces, rows of books,
boxes, mugs, papers) stand on tables, shelves and counters. Walls, floors, ceilings and large furniture faces
carry photographic catalogue textures or procedural materials at their physical scale.

Same conventions as ``synth/scenes.py`` (metres, z up, floor at z = 0, plane normals from the seen side into the
surface). Planes of meshes come from ``synth/planar.py``: connected coplanar face regions above an area
threshold get global plane ids (table tops, cabinet sides, shelf boards, doors), the rest is non-plane.
Rotations are about the vertical only; placed objects never interpenetrate (their boxes are disjoint, except
an object standing on a support surface inside its free space, see :class:`Placement`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass

import mapbox_earcut
import numpy as np

from seqplanes.synth import objects, options
from seqplanes.synth.assets import Catalog, CatalogPiece, CatalogTexture
from seqplanes.synth.materials import Material, image_pyramid, photo_material, sample_material
from seqplanes.synth.objects import BOX_KINDS, Model, catalog_model, make_model
from seqplanes.synth.planar import face_normals_areas
from seqplanes.synth.scenes import (
    Obstacle,
    Room,
    Surface,
    _convex_overlap,
    _footprint,
    _frame_for,
    _is_convex,
    _is_manhattan,
    _plan_general,
    _plan_manhattan,
    _polygon_area,
    point_in_polygon,
    polygon_edge_distance,
)

ROOM_TYPES = ("bedroom", "living", "kitchen", "office", "corridor")
_ROOM_TYPE_P = (0.3, 0.3, 0.2, 0.2)  # of the first four; whether a room is a corridor is drawn on a stream of its own
CORRIDOR_SHARE = 0.1  # share of drawn rooms that are corridors (the other seeds keep the rooms they always had)
# small objects per support surface: Poisson with mean min(max, base + per_m2 x its area); real desks and shelves
# hold many (bottles, cans, boxes, papers): 1.2 m2 of table gets ~9, a 0.3 m2 shelf board ~3.6
CLUTTER_BASE, CLUTTER_PER_M2, CLUTTER_MAX = 1.5, 7.0, 9.0
MAX_MODEL_BYTES = 1_500_000  # larger OBJ files (over ~30 000 triangles; 5% of the furniture package) are left out
_FLAT = Material(family="paint", colors=np.full((3, 3), 0.5), scale=1.0, strength=0.0, seed=0)
_UP = np.array([0.0, 0.0, 1.0])

# --------------------------------------------------------------------------------------------------
# what a catalogue piece is for
# --------------------------------------------------------------------------------------------------

_SKIP_CATEGORIES = {"exterior", "vehicles", "characters", "staircases", "bathroom"}
_SKIP_NAMES = re.compile(r"stair|railing|light source|mannequin|garage|fireplace|piano|aquarium|loft|bunk|corner|"
                         r"triangle|spotlight|hatch|blind|curtain|swing|pool|tent|escalator|elevator|goal|"
                         r"trampoline|dog|cat\b|horse|statue|christmas|hammock|sign\b|money|billet|car\b|"
                         r"\boven|\bhob\b|cooktop|induction")  # the last: built-in appliances, not table objects
# (role, name pattern, (height range), (largest footprint side range)), first match wins
_ROLE_RULES = (
    ("bedside", r"bedside|night ?stand|night table", (0.3, 0.8), (0.25, 0.7)),
    ("bed", r"\bbed\b|\bbed\d|futon", (0.25, 1.3), (1.7, 2.5)),
    ("wardrobe", r"wardrobe|armoire|closet|glass door cabinet|high cabinet|locker", (1.3, 2.5), (0.5, 2.5)),
    ("bookcase", r"bookcase|book ?shel|shelves|shelving|shelf", (0.7, 2.5), (0.5, 2.0)),
    ("kitchen_upper", r"upper|hood|wall cabinet", (0.3, 1.2), (0.3, 1.5)),
    ("fridge", r"fridge|refrigerator|freezer", (1.4, 2.2), (0.5, 1.0)),
    ("kitchen_base", r"cabinet|cooker|dishwasher|sink|washer|stove|drawer|fridge|oven", (0.75, 1.1), (0.4, 1.3)),
    ("tv_unit", r"tv unit|tv stand|tv cabinet|television cabinet|tv table|tv-stand", (0.3, 1.0), (0.6, 2.2)),
    ("tv", r"\btv\b|television|monitor", (0.3, 1.0), (0.4, 1.5)),
    ("sofa", r"sofa|couch|settee", (0.6, 1.1), (1.3, 2.6)),
    ("armchair", r"armchair|arm chair|fauteuil|lounge chair|relax", (0.6, 1.2), (0.55, 1.1)),
    ("coffee_table", r"coffee table|low table|side table|coffee-table", (0.3, 0.55), (0.5, 1.5)),
    ("desk", r"desk", (0.65, 0.85), (0.9, 2.0)),
    ("table", r"table", (0.65, 0.82), (0.7, 2.2)),
    ("chair", r"chair|stool", (0.4, 1.15), (0.3, 0.7)),
    ("dresser", r"chest|dresser|drawer|commode|sideboard|buffet|cupboard|cabinet|filing", (0.45, 1.3), (0.4, 2.0)),
    ("radiator", r"radiator", (0.3, 1.0), (0.3, 1.5)),
    ("plant", r"plant|ficus|palm|cactus|bamboo|yucca|orchid|flower|bonsai", (0.6, 2.0), (0.2, 1.0)),
)
_ROLE_PATTERNS = tuple((role, re.compile(p), hr, sr) for role, p, hr, sr in _ROLE_RULES)
_SOFT = ("bed", "sofa", "armchair")


def piece_role(piece: CatalogPiece) -> str:
    """What a room uses a catalogue piece for: door, window, bed, wardrobe, bookcase, kitchen_base, kitchen_upper,
    fridge, tv_unit, tv, sofa, armchair, coffee_table, desk, table, chair, dresser, radiator, plant, lamp
    (pendant), floor_lamp, table_lamp, small (an object for tables and shelves), or skip."""
    name = piece.name.lower()
    cat = piece.category.lower()
    if piece.staircase or (piece.model_size > MAX_MODEL_BYTES) or cat in _SKIP_CATEGORIES or _SKIP_NAMES.search(name):
        return "skip"
    if piece.door_or_window:
        if not piece.rectangular_opening:
            return "skip"
        if "window" in name and 0.4 <= piece.width <= 2.0 and 0.5 <= piece.height <= 2.3:
            return "window"
        if "door" in name and piece.elevation < 0.05 and 1.85 <= piece.height <= 2.3 and 0.6 <= piece.width <= 1.2:
            return "door"
        return "skip"
    side = max(piece.width, piece.depth)
    if cat == "lights":
        if "pendant" in name or "ceiling" in name or "chandelier" in name:
            return "lamp" if piece.height <= 1.0 else "skip"
        if piece.elevation < 0.05 and 1.2 <= piece.height <= 2.0 and side <= 0.6:
            return "floor_lamp"
        if piece.elevation < 0.05 and piece.height <= 0.7 and side <= 0.5:
            return "table_lamp"
        return "skip"
    for role, pat, (h0, h1), (s0, s1) in _ROLE_PATTERNS:
        if pat.search(name):
            if role == "kitchen_base" and "kitchen" not in cat:
                continue
            if role == "plant" and piece.height < 0.6:
                break  # a small plant or flowers: an object for a table
            if h0 <= piece.height <= h1 and s0 <= side <= s1:
                return role
            # the wrong size for this role: a later rule may fit (a low fridge is a kitchen base unit)
    if piece.movable and side <= 0.6 and piece.height <= 0.6 and piece.elevation < 0.05 and min(
            piece.width, piece.depth) >= 0.04:
        return "small"
    return "skip"


def catalog_roles(catalog: Catalog) -> dict[str, tuple[CatalogPiece, ...]]:
    """Pieces by :func:`piece_role` (catalogue order), skips left out (computed once per catalogue)."""
    def make():
        out: dict[str, list[CatalogPiece]] = {}
        for p in catalog.pieces:
            r = piece_role(p)
            if r != "skip":
                out.setdefault(r, []).append(p)
        return {k: tuple(v) for k, v in out.items()}

    return catalog.cached(("roles",), make)


# --------------------------------------------------------------------------------------------------
# placements
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Placement:
    """One placed object: its box ``[-w/2, w/2] x [-d/2, d/2] x [z0, z0 + h]`` in a frame turned by ``yaw``
    about z at ``center``. ``support`` names the placement it stands on (inside that one's box, on a support
    surface at ``support_z`` with ``support_clearance`` metres free above: the only allowed box overlap)."""

    name: str
    role: str
    source: str
    center: tuple[float, float]
    yaw: float
    z0: float
    size: tuple[float, float, float]
    support: str | None = None
    support_z: float = 0.0
    support_clearance: float = math.inf

    def footprint(self, grow: float = 0.0) -> np.ndarray:
        w, d, _ = self.size
        return _footprint(self.center, self.yaw, (-w / 2 - grow, -d / 2 - grow), (w / 2 + grow, d / 2 + grow))

    @property
    def z1(self) -> float:
        return self.z0 + self.size[2]


def boxes_overlap(a: Placement, b: Placement, gap: float = 0.0) -> bool:
    """Whether two placements' boxes overlap (footprints by separating axes, heights as intervals), ``gap``
    metres of clearance required."""
    if a.z0 >= b.z1 + gap or b.z0 >= a.z1 + gap:
        return False
    return _convex_overlap(a.footprint(), b.footprint(), gap)


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class _Layout:
    """The room's floor plan with what stands in it: 3D boxes that new pieces must avoid."""

    def __init__(self, poly: np.ndarray, H: float, rng: np.random.Generator):
        self.poly, self.H, self.rng = poly, H, rng
        self.edges = []
        for i in range(len(poly)):
            a, b = poly[i], poly[(i + 1) % len(poly)]
            L = float(np.linalg.norm(b - a))
            e = (b - a) / L
            self.edges.append((a, e, np.array([-e[1], e[0]]), L))
        self.blockers: list[tuple[np.ndarray, float, float, str]] = []  # (footprint, z0, z1, owner)
        self._boxes: list[list[float]] = []  # their bounding boxes, for a quick first test
        self.placements: list[Placement] = []
        self.openings: list[dict] = []
        self.models: dict[str, tuple[Model, dict | None]] = {}
        self.wall_items: dict[int, list[tuple[float, float, float, float]]] = {i: [] for i in range(len(poly))}

    def fits(self, fp: np.ndarray, z0: float, z1: float, ignore: tuple[str, ...] = (), gap: float = 0.02) -> bool:
        """Whether a footprint ``fp`` occupied from ``z0`` to ``z1`` stands inside the room, under the ceiling and
        ``gap`` clear of every blocker (but those named in ``ignore``)."""
        if not np.all(point_in_polygon(fp, self.poly)):
            return False
        if np.any(point_in_polygon(self.poly, fp)):  # a reflex corner of the room inside the footprint
            return False
        if z1 > self.H - 0.05:
            return False
        if not self.blockers:
            return True
        lo, hi = fp.min(axis=0) - gap, fp.max(axis=0) + gap
        b = np.asarray(self._boxes)  # [n, 6]: x0, y0, x1, y1, z0, z1 of each blocker
        near = np.flatnonzero((b[:, 0] < hi[0]) & (b[:, 2] > lo[0]) & (b[:, 1] < hi[1]) & (b[:, 3] > lo[1])
                              & (b[:, 4] < z1) & (b[:, 5] > z0))
        for k in near:  # the exact (separating axes) test only where the bounding boxes meet
            bfp, _, _, owner = self.blockers[k]
            if owner not in ignore and _convex_overlap(fp, bfp, gap):
                return False
        return True

    def block(self, fp: np.ndarray, z0: float, z1: float, owner: str) -> None:
        """Keep later pieces out of the box ``fp x [z0, z1]``."""
        self.blockers.append((fp, z0, z1, owner))
        self._boxes.append([*fp.min(axis=0), *fp.max(axis=0), z0, z1])

    def add(self, p: Placement, block: bool = True, model: Model | None = None, force: dict | None = None) -> None:
        """Place ``p`` (drawn with ``model``, materials ``force`` d as in ``_look``); ``block``: later pieces avoid
        its box."""
        self.placements.append(p)
        if model is not None:
            self.models[p.name] = (model, force)
        if block:
            self.block(p.footprint(), p.z0, p.z1, p.name)

    def floor_coverage(self) -> float:
        """Share of the floor under pieces standing on it."""
        a = sum(p.size[0] * p.size[1] for p in self.placements if p.support is None and p.z0 < 0.3
                and p.role not in ("door", "window", "picture", "curtain"))
        return a / abs(_polygon_area(self.poly))

    def name(self, role: str) -> str:
        return f"{role}_{len(self.placements)}"

    def wall_pose(self, i: int, t: float, depth: float, gap: float = 0.01) -> tuple[np.ndarray, float]:
        """Centre and yaw of a piece whose back touches wall ``i`` at ``t`` along it (front facing the room)."""
        a, e, m, _ = self.edges[i]
        return a + e * t + m * (depth / 2 + gap), math.atan2(m[1], m[0]) - math.pi / 2

    def random_wall(self, min_length: float) -> int | None:
        lengths = np.array([ed[3] for ed in self.edges])
        ok = lengths >= min_length
        if not ok.any():
            return None
        w = np.where(ok, lengths, 0.0)
        return int(self.rng.choice(len(lengths), p=w / w.sum()))

    def against_wall(self, role: str, source: str, size, z0: float = 0.0, wall: int | None = None,
                     t: float | None = None, tries: int = 30, ignore: tuple[str, ...] = ()) -> Placement | None:
        w, d, h = size
        for _ in range(tries if t is None else 1):
            i = wall if wall is not None else self.random_wall(w + 0.1)
            if i is None:
                return None
            L = self.edges[i][3]
            if L < w + 0.04:
                if wall is not None:
                    return None
                continue
            tt = t if t is not None else float(self.rng.uniform(w / 2 + 0.02, L - w / 2 - 0.02))
            c, yaw = self.wall_pose(i, tt, d)
            p = Placement(self.name(role), role, source, (float(c[0]), float(c[1])), yaw, z0, tuple(size))
            if self.fits(p.footprint(), z0, z0 + h, ignore=ignore):
                return p
        return None

    def free_standing(self, role: str, source: str, size, yaw: float | None = None, near: np.ndarray | None = None,
                      spread: float = 0.4, margin: float = 0.5, tries: int = 40) -> Placement | None:
        w, d, h = size
        lo, hi = self.poly.min(axis=0), self.poly.max(axis=0)
        for _ in range(tries):
            c = near + self.rng.normal(0, spread, 2) if near is not None else self.rng.uniform(lo, hi)
            if not point_in_polygon(c[None], self.poly)[0] or polygon_edge_distance(c[None], self.poly)[0] < margin:
                continue
            yy = yaw if yaw is not None else self.wall_yaw()
            p = Placement(self.name(role), role, source, (float(c[0]), float(c[1])), yy, 0.0, tuple(size))
            if self.fits(p.footprint(), 0.0, h):
                return p
        return None

    def wall_yaw(self) -> float:
        """A yaw aligned with a random wall (people line furniture up with walls)."""
        a, e, m, _ = self.edges[int(self.rng.integers(len(self.edges)))]
        return math.atan2(e[1], e[0]) + (math.pi / 2) * int(self.rng.integers(4))


# --------------------------------------------------------------------------------------------------
# materials
# --------------------------------------------------------------------------------------------------


def _tint(rng: np.random.Generator, brightness=(0.75, 1.15), hue: float = 0.05) -> np.ndarray:
    return rng.uniform(*brightness) * np.exp(rng.normal(0.0, hue, 3))


def _photo(catalog: Catalog, tex: CatalogTexture, rng: np.random.Generator, scale: float = 1.0,
           brightness=(0.75, 1.15)) -> Material:
    levels = catalog.cached(("pyramid", tex.archive, tex.image),
                            lambda: image_pyramid(catalog.texture_image(tex.archive, tex.image)))
    return photo_material(levels, (tex.width * scale, tex.height * scale), _tint(rng, brightness),
                          seed=int(rng.integers(0, 2**31 - 1)))


_BAD_TEXTURES = re.compile(r"grass|pebble|box tree|paving|sky|cloud")


def _textures(catalog: Catalog, category: str) -> list[CatalogTexture]:
    if category == "sky":
        return [t for t in catalog.textures if t.category.lower() == "sky"]
    return [t for t in catalog.textures if t.category.lower() == category and not _BAD_TEXTURES.search(t.name.lower())]


def _wall_paint(rng: np.random.Generator) -> Material:
    """Paint as most real walls have it: white, off-white or greige, now and then a light tint."""
    if rng.random() < 0.75:
        v = rng.uniform(0.78, 0.95)
        warm = rng.uniform(-0.02, 0.05)
        base = np.array([v * (1 + warm), v, v * (1 - warm)])
    else:
        base = np.asarray(sample_material(rng, "wall").colors[0]) ** (1 / 2.2)
        base = 0.55 * base + 0.45 * rng.uniform(0.75, 0.92)  # a tint, not a saturated colour
    return _paint(rng, np.clip(base, 0, 1) ** 2.2)


def surface_material(rng: np.random.Generator, kind: str, catalog: Catalog) -> Material:
    """Wall, floor or ceiling material: a photographic catalogue texture at its real size (floors more often than
    walls: most real walls are plain paint) or a procedural family, with colour and brightness variation."""
    pool = _textures(catalog, "wall" if kind == "ceiling" else kind)
    if kind == "ceiling":
        pool = [t for t in pool if "rough" in t.name.lower()]
        if pool and rng.random() < 0.08:
            return _photo(catalog, pool[int(rng.integers(len(pool)))], rng, brightness=(0.9, 1.2))
        return _wall_paint(rng) if rng.random() < 0.85 else sample_material(rng, "ceiling")
    if kind == "wall":
        r = rng.random()
        if pool and r < 0.15:
            return _photo(catalog, pool[int(rng.integers(len(pool)))], rng)
        if r < 0.9:
            return _wall_paint(rng)
        return sample_material(rng, "wall")
    if pool and rng.random() < 0.6:
        return _photo(catalog, pool[int(rng.integers(len(pool)))], rng)
    return sample_material(rng, kind)


def _hsv(rgb: np.ndarray) -> tuple[float, float, float]:
    import colorsys

    return colorsys.rgb_to_hsv(*np.clip(np.asarray(rgb, float) ** (1 / 2.2), 0, 1))


def _wood(rng: np.random.Generator, base: np.ndarray) -> Material:
    light = np.clip(base, 0.01, 0.9)
    dark = light * rng.uniform(0.45, 0.75)
    return Material(family="wood", colors=np.stack([light, dark, dark * 0.5]), scale=float(rng.uniform(0.4, 1.0)),
                    strength=float(rng.uniform(0.3, 0.8)), seed=int(rng.integers(0, 2**31 - 1)))


def _paint(rng: np.random.Generator, base: np.ndarray) -> Material:
    c = np.clip(base, 0.01, 0.9)
    return Material(family="paint", colors=np.stack([c, c * 0.92, c * 0.85]), scale=float(rng.uniform(0.3, 1.0)),
                    strength=float(rng.uniform(0.01, 0.04)), seed=int(rng.integers(0, 2**31 - 1)))


@dataclass
class _Look:
    albedo: np.ndarray  # [M, 3]
    materials: list  # [M] Material or None (then the albedo colour per triangle)
    gloss: np.ndarray  # [M]


def _look(model: Model, role: str, rng: np.random.Generator, catalog: Catalog | None,
          force: dict | None = None) -> _Look:
    """Colours and materials of one placed copy: brightness and hue jitter, new fabric colours for soft pieces,
    large planar faces of wood-like or plain materials textured at physical scale; ``force`` maps a material
    index to the :class:`Material` it must have (a picture's canvas)."""
    M = len(model.albedo)
    albedo = model.albedo * _tint(rng, (0.8, 1.15), 0.04)[None, :]
    mats: list = [None] * M
    gloss = np.zeros(M)
    woods = [t for t in (catalog.textures if catalog else ()) if "wood" in t.name.lower()]
    fabric = rng.random() < 0.6
    for k in range(M):
        h, s, v = _hsv(model.albedo[k])
        m = model.mesh.materials[k]
        gloss[k] = float(np.clip(0.25 * m.specular, 0.0, 0.08)) if m.shininess > 20 else 0.0
        if force and k in force:
            mats[k] = force[k]
            albedo[k] = np.asarray(force[k].colors[0])
            continue
        if role in _SOFT and fabric and not (0.03 < h < 0.13 and s > 0.3) and v > 0.15:
            albedo[k] = sample_material(rng, "fabric").colors[0] * rng.uniform(0.7, 1.1)
        if model.plane_area[k] < 0.08:
            continue
        if 0.02 < h < 0.14 and s > 0.25 and rng.random() < 0.8:  # wood-like: grain at real scale
            if woods and rng.random() < 0.15:
                mats[k] = _photo(catalog, woods[int(rng.integers(len(woods)))], rng, brightness=(0.6, 1.0))
            else:
                mats[k] = _wood(rng, albedo[k])
        elif s < 0.2 and rng.random() < 0.5:
            mats[k] = _paint(rng, albedo[k])
        if mats[k] is not None and mats[k].family != "photo":
            albedo[k] = mats[k].colors[0]
    return _Look(albedo=np.clip(albedo, 0.005, 0.92), materials=mats, gloss=gloss)


# --------------------------------------------------------------------------------------------------
# turning placements into surfaces
# --------------------------------------------------------------------------------------------------


class _Surfaces:
    """Collects surfaces with consecutive plane ids."""

    def __init__(self):
        self.surfaces: list[Surface] = []
        self.next_id = 1

    def plane(self, kind: str, obj: str, verts: np.ndarray, tris: np.ndarray, material: Material, normal: np.ndarray,
              axes: tuple[np.ndarray, np.ndarray] | None = None, emission: float = 0.0,
              tri_albedo: np.ndarray | None = None, gloss: float = 0.0, uv: dict | None = None) -> None:
        """A planar face whose ``normal`` points from the side it is seen from into it; ``uv``: the uv-texture
        fields of :class:`Surface` (``tri_texture``, ``tri_uv``, ``textures``) of a textured mesh face."""
        verts = np.asarray(verts, float)
        n = np.asarray(normal, float)
        n = n / np.linalg.norm(n)
        u, v = axes if axes is not None else _frame_for(n)
        self.surfaces.append(Surface(
            plane_id=self.next_id, kind=kind, obj=obj, vertices=verts, triangles=np.asarray(tris, np.int32),
            material=material, normal=n, offset=float(np.mean(verts @ n)), origin=verts[0].copy(), axis_u=u,
            axis_v=v, emission=float(emission), tri_albedo=tri_albedo, gloss=float(gloss), **(uv or {})))
        self.next_id += 1

    def quad(self, kind, obj, p0, du, dv, material, viewer, axes=None, emission: float = 0.0) -> None:
        p0, du, dv = (np.asarray(x, float) for x in (p0, du, dv))
        verts = np.stack([p0, p0 + du, p0 + du + dv, p0 + dv])
        n = np.cross(du, dv)
        if np.dot(n, p0 - viewer) < 0:
            n = -n
        self.plane(kind, obj, verts, [[0, 1, 2], [0, 2, 3]], material, n, axes, emission)

    def model(self, model: Model, p: Placement, look: _Look) -> None:
        """Surfaces of a placed model: one plane per planar region, one non-planar mesh for the rest."""
        R = _rot(p.yaw)
        X = model.mesh.vertices @ R.T + np.array([p.center[0], p.center[1], p.z0])
        T = model.mesh.triangles
        mat = model.mesh.tri_material
        alb = look.albedo[mat]
        reg = model.regions
        # a textured material keeps its image (uv) unless the look gave it a material of its own
        textured = np.array([bool(model.textures) and model.textures[k] is not None and look.materials[k] is None
                             for k in range(len(model.albedo))] + [False])
        tri_textured = textured[mat]
        if tri_textured.any():
            tri_textured &= np.isfinite(model.mesh.corner_uv).all(axis=(1, 2))

        def uv_of(sel: np.ndarray) -> dict:
            """The :class:`Surface` uv-texture fields of triangles ``sel`` (empty where none is textured)."""
            t = tri_textured[sel]
            if not t.any():
                return {}
            used = np.unique(mat[sel][t])
            local = np.full(len(model.albedo), -1, np.int16)
            local[used] = np.arange(len(used), dtype=np.int16)
            return {"tri_texture": np.where(t, local[mat[sel]], -1).astype(np.int16),
                    "tri_uv": np.nan_to_num(model.mesh.corner_uv[sel]).astype(np.float32),
                    "textures": tuple(model.textures[int(k)] for k in used)}

        for r in range(reg.count):
            sel = np.flatnonzero(reg.labels == r)
            used = np.unique(mat[sel])
            uniq, inv = np.unique(T[sel].reshape(-1), return_inverse=True)
            verts, tris = X[uniq], inv.reshape(-1, 3)
            outward = R @ reg.normals[r]
            normal = -outward
            if abs(outward[2]) > 0.9:  # horizontal: texture axes along the piece's width and depth
                au, av = R[:, 0] - normal * (R[:, 0] @ normal), R[:, 1] - normal * (R[:, 1] @ normal)
                au, av = au / np.linalg.norm(au), av / np.linalg.norm(av)
                axes = (au, av)
            else:
                axes = _frame_for(normal)
            single = look.materials[int(used[0])] if len(used) == 1 else None
            # highlights only on large faces (table tops, cabinet doors): they are what one sees shine
            self.plane(p.role, p.name, verts, tris, single if single is not None else _FLAT, normal, axes,
                       tri_albedo=None if single is not None else alb[sel].astype(np.float32),
                       gloss=float(look.gloss[used].max()) if reg.areas[r] >= 0.25 else 0.0,
                       uv=None if single is not None else uv_of(sel))
        rest = np.flatnonzero(reg.labels < 0)
        if rest.size:
            V = X[T[rest]].reshape(-1, 3)
            fn, _ = face_normals_areas(X, T[rest])
            N = (model.mesh.corner_normals[rest].reshape(-1, 3).astype(np.float64)) @ R.T
            bad = ~np.isfinite(N).all(axis=1)
            N[bad] = np.repeat(fn, 3, axis=0)[bad]
            self.surfaces.append(Surface(
                plane_id=0, kind=p.role, obj=p.name, vertices=V, triangles=np.arange(len(V), dtype=np.int32).reshape(
                    -1, 3), material=_FLAT, normal=np.zeros(3), offset=0.0, origin=np.array([*p.center, 0.0]),
                axis_u=np.zeros(3), axis_v=np.zeros(3), vertex_normals=N, tri_albedo=alb[rest].astype(np.float32),
                **uv_of(rest)))


# --------------------------------------------------------------------------------------------------
# walls with openings
# --------------------------------------------------------------------------------------------------


def _wall_triangles(L: float, H: float, openings: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """2D (t along the wall, z) outline of a wall with its doors as notches in the bottom edge and its windows as
    holes, triangulated: ``(points [P, 2], triangles [T, 3])``."""
    doors = sorted((o for o in openings if o["z0"] < 1e-6), key=lambda o: o["t0"])
    outer = [(0.0, 0.0)]
    for o in doors:
        outer += [(o["t0"], 0.0), (o["t0"], o["z1"]), (o["t1"], o["z1"]), (o["t1"], 0.0)]
    outer += [(L, 0.0), (L, H), (0.0, H)]
    rings = [np.array(outer)]
    for o in openings:
        if o["z0"] >= 1e-6:
            rings.append(np.array([(o["t0"], o["z0"]), (o["t0"], o["z1"]), (o["t1"], o["z1"]), (o["t1"], o["z0"])]))
    pts = np.concatenate(rings)
    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    tris = mapbox_earcut.triangulate_float64(pts, ends).reshape(-1, 3)
    return pts, tris


# --------------------------------------------------------------------------------------------------
# the room
# --------------------------------------------------------------------------------------------------


def make_furnished_room(seed: int, catalog: Catalog, *, room_type: str | None = None) -> Room:
    """The furnished room of ``seed`` (deterministic for a given catalogue): a floor plan as in
    ``scenes.make_room`` (no slopes or steps), doors and windows of the catalogue in the walls, furniture of
    ``room_type`` (drawn when None) filled up to a floor coverage, pictures, curtains, objects on every support
    surface and a few on the floor, ceiling lights (some under catalogue lamps), daylight through the windows."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA7A]))
    roles = catalog_roles(catalog)
    if room_type is None:
        corridor = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC0DD])).random() < CORRIDOR_SHARE
        room_type = ROOM_TYPES[int(rng.choice(4, p=_ROOM_TYPE_P))]
        room_type = "corridor" if corridor else room_type
    if room_type not in ROOM_TYPES:
        raise ValueError(f"room_type must be one of {ROOM_TYPES}, got {room_type!r}")
    if room_type == "corridor":
        poly = _plan_corridor(rng)
    else:
        poly = _plan_general(rng) if rng.random() < 0.2 else _plan_manhattan(rng)
    if _polygon_area(poly) < 0:
        poly = poly[::-1].copy()
    yaw0 = rng.uniform(-np.pi, np.pi)
    R2 = np.array([[math.cos(yaw0), -math.sin(yaw0)], [math.sin(yaw0), math.cos(yaw0)]])
    poly = (poly - poly.mean(axis=0)) @ R2.T + rng.uniform(-1, 1, 2)
    H = float(rng.uniform(2.4, 3.0))
    L = _Layout(poly, H, rng)
    S = _Surfaces()

    def model_of(piece: CatalogPiece) -> Model | None:
        return catalog_model(catalog, piece)

    _place_openings(L, roles, model_of, rng, corridor=room_type == "corridor")
    wall_mat = surface_material(rng, "wall", catalog)
    for i, (a, e, m, Lw) in enumerate(L.edges):
        ops = [o for o in L.openings if o["wall"] == i]
        mat = wall_mat if rng.random() < 0.8 else surface_material(rng, "wall", catalog)
        pts, tris = _wall_triangles(Lw, H, ops)
        V = np.c_[a[0] + e[0] * pts[:, 0], a[1] + e[1] * pts[:, 0], pts[:, 1]]
        S.plane("wall", "room", V, tris, mat, np.array([-m[0], -m[1], 0.0]),
                axes=(np.array([e[0], e[1], 0.0]), _UP.copy()))
    tris = mapbox_earcut.triangulate_float64(poly, np.array([len(poly)], np.uint32)).reshape(-1, 3)
    floor_mat = surface_material(rng, "floor", catalog)
    S.plane("floor", "room", np.c_[poly, np.zeros(len(poly))], tris, floor_mat, np.array([0.0, 0.0, -1.0]),
            axes=(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])),
            gloss=0.06 if floor_mat.family in ("photo", "tiles", "wood") else 0.0)
    S.plane("ceiling", "room", np.c_[poly, np.full(len(poly), H)], tris, surface_material(rng, "ceiling", catalog),
            np.array([0.0, 0.0, 1.0]), axes=(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])))
    window_lights = _emit_openings(L, S, catalog, rng)

    _furnish(L, roles, room_type, model_of, rng)
    _curtains(L, rng)
    _wall_decor(L, rng, room_type)
    _floor_clutter(L, rng)
    supports = []
    for p in list(L.placements):
        if p.support is None and p.name in L.models:
            R = _rot(p.yaw)[:2, :2]
            for sp in L.models[p.name][0].supports:
                supports.append((p, sp.triangles @ R.T + np.asarray(p.center), p.z0 + sp.z, sp.clearance, sp.area))
    _clutter(L, supports, roles, model_of, rng, room_type)
    lights, rgbs = _lights(L, roles, model_of, rng, window_lights)
    for p in L.placements:
        if p.name in L.models:
            model, force = L.models[p.name]
            S.model(model, p, _look(model, p.role, rng, catalog, force))
    _baseboards(L, S, rng)
    # light bouncing off walls fills real rooms: a stronger ambient term than procedural rooms', which the renderer
    # darkens in corners and under furniture (ambient occlusion)
    n_ceiling = len(rgbs) - len(window_lights)
    ambient = rgbs[:n_ceiling].sum(axis=0) / 3 * rng.uniform(0.35, 0.7) * (0.9 + 0.2 * rng.random(3))
    if window_lights:
        ambient = ambient + rgbs[n_ceiling:].sum(axis=0) * rng.uniform(0.05, 0.1)
    obstacles = tuple(Obstacle(p.footprint(), top=p.z1) for p in L.placements if p.role not in ("door", "window"))
    n_furniture = sum(1 for p in L.placements if p.support is None and p.role not in ("door", "window"))
    return Room(seed=int(seed), surfaces=tuple(S.surfaces), floor_polygon=poly, height=H, obstacles=obstacles,
                lights=lights, light_rgb=rgbs, ambient=ambient, manhattan=_is_manhattan(poly), slope=None,
                placements=tuple(L.placements),
                info={"walls": len(poly), "convex": _is_convex(poly), "furniture": n_furniture,
                      "objects": sum(1 for p in L.placements if p.support is not None), "slope": False,
                      "step": False, "style": "catalogue", "room_type": room_type,
                      "doors": sum(1 for o in L.openings if o["role"] == "door"),
                      "windows": sum(1 for o in L.openings if o["role"] == "window"),
                      "catalog": catalog.fingerprint})


def _choose(rng: np.random.Generator, pieces, fit=None) -> CatalogPiece | None:
    cand = [p for p in pieces if fit is None or fit(p)]
    return cand[int(rng.integers(len(cand)))] if cand else None


def _size(p: CatalogPiece) -> tuple[float, float, float]:
    return (p.width, p.depth, p.height)


def _plan_corridor(rng: np.random.Generator) -> np.ndarray:
    """A corridor's floor polygon: 1.5-2.6 m wide and 5-10 m long, straight (70%) or turning a corner into a
    second arm of 2.5-5 m (an L, 6 walls)."""
    w, length = rng.uniform(1.5, 2.6), rng.uniform(5.0, 10.0)
    if rng.random() < 0.7:
        return np.array([[0, 0], [length, 0], [length, w], [0, w]], float)
    arm = rng.uniform(2.5, 5.0)
    return np.array([[0, 0], [length, 0], [length, w + arm], [length - w, w + arm], [length - w, w], [0, w]], float)


def _place_openings(L: _Layout, roles: dict, model_of, rng: np.random.Generator, corridor: bool = False) -> None:
    """Doors (1-2) and windows (0-3) on the walls, not overlapping each other or the room's corners; a corridor
    has 2-5 doors and at most one window."""
    if corridor:
        plan = [("door", int(rng.integers(2, 6))), ("window", int(rng.random() < 0.4))]
    else:
        plan = [("door", int(rng.choice([1, 2], p=[0.7, 0.3])))]
        plan.append(("window", int(rng.choice(4, p=[0.12, 0.43, 0.33, 0.12]))))
    for role, n in plan:
        for _ in range(n):
            piece = _choose(rng, roles.get(role, ()))
            if piece is None or model_of(piece) is None:
                continue
            for _try in range(20):
                i = L.random_wall(piece.width + 0.5)
                if i is None:
                    break
                a, e, m, Lw = L.edges[i]
                t0 = float(rng.uniform(0.25, Lw - piece.width - 0.25))
                z0 = piece.elevation if role == "window" else 0.0
                if role == "window" and z0 + piece.height > L.H - 0.12:
                    z0 = L.H - 0.12 - piece.height
                    if z0 < 0.05:
                        break
                z1 = z0 + piece.height
                if any(o["wall"] == i and t0 < o["t1"] + 0.3 and o["t0"] < t0 + piece.width + 0.3 for o in L.openings):
                    continue
                thick = piece.wall_thickness if piece.wall_thickness is not None else piece.depth - piece.wall_distance
                thick = float(np.clip(thick, 0.02, piece.depth))
                y_wall = -piece.depth / 2 + piece.wall_distance + thick  # model-frame y of the wall's room side
                if y_wall > piece.depth / 2 + 1e-9 or y_wall < -piece.depth / 2:
                    y_wall = piece.depth / 2
                wall_pt = a + e * (t0 + piece.width / 2)
                c = wall_pt - m * y_wall
                yaw = math.atan2(m[1], m[0]) - math.pi / 2
                p = Placement(L.name(role), role, piece.id, (float(c[0]), float(c[1])), yaw, z0, _size(piece))
                L.openings.append({"wall": i, "t0": t0, "t1": t0 + piece.width, "z0": z0, "z1": z1, "role": role,
                                   "depth": y_wall + piece.depth / 2, "placement": p.name})
                L.wall_items[i].append((t0, t0 + piece.width, z0, z1))
                L.add(p, block=False, model=model_of(piece))
                # keep what stands in front clear: a door's swing, a window's sill (taller pieces stay away)
                reach = 0.95 if role == "door" else 0.3
                strip = np.array([a + e * (t0 - 0.05), a + e * (t0 + piece.width + 0.05),
                                  a + e * (t0 + piece.width + 0.05) + m * reach, a + e * (t0 - 0.05) + m * reach])
                L.block(strip, z0 if role == "window" else 0.0, z1, p.name)
                break


def _emit_openings(L: _Layout, S: _Surfaces, catalog: Catalog, rng: np.random.Generator) -> list[tuple]:
    """Reveals (jambs, sill, lintel) through the wall and the view behind each opening (daylight for windows, a
    dark corridor for doors); returns window lights ``(position, rgb)``, set just outside each window."""
    sky = _textures(catalog, "sky")
    reveal_mat = sample_material(rng, "wall")
    lights = []
    for o in L.openings:
        a, e, m, _ = L.edges[o["wall"]]
        e3, m3 = np.array([e[0], e[1], 0.0]), np.array([m[0], m[1], 0.0])
        window = o["role"] == "window"
        depth = o["depth"] + (0.3 if window else 0.02)  # the wall's thickness, and for windows a bit of outside
        t0, t1, z0, z1 = o["t0"], o["t1"], o["z0"], o["z1"]

        def P(t, z, s=0.0, a=a, e=e, m3=m3):  # the point t along the wall, at height z, s behind its room side
            return np.array([a[0] + e[0] * t, a[1] + e[1] * t, z]) - m3 * s

        name = o["placement"] + "_reveal"
        mid = P((t0 + t1) / 2, (z0 + z1) / 2, depth / 2)
        S.quad("reveal", name, P(t0, z0, -5e-4), -m3 * (depth + 5e-4), [0, 0, z1 - z0], reveal_mat, mid,
               axes=(-m3, _UP.copy()))
        S.quad("reveal", name, P(t1, z0, -5e-4), -m3 * (depth + 5e-4), [0, 0, z1 - z0], reveal_mat, mid,
               axes=(-m3, _UP.copy()))
        S.quad("reveal", name, P(t0, z1, -5e-4), e3 * (t1 - t0), -m3 * (depth + 5e-4), reveal_mat, mid,
               axes=(e3, -m3))
        # the sill of a window, the threshold of a door (which also closes the gap under it, at floor level)
        S.quad("sill" if z0 > 1e-6 else "threshold", name, P(t0, z0, -5e-4), e3 * (t1 - t0), -m3 * (depth + 5e-4),
               reveal_mat, mid, axes=(e3, -m3))
        view = P(t0 - 0.03, z0 - 0.03, depth)
        du, dv = e3 * (t1 - t0 + 0.06), np.array([0.0, 0.0, z1 - z0 + 0.06])
        if window:
            if sky and rng.random() < 0.6:
                mat = _photo(catalog, sky[int(rng.integers(len(sky)))], rng, scale=float(rng.uniform(2.0, 4.0)),
                             brightness=(0.8, 1.2))
            else:
                mat = sample_material(rng, "window")
            S.quad("window", o["placement"] + "_view", view, du, dv, mat, mid + m3 * 0.5, axes=(e3, _UP.copy()),
                   emission=float(rng.uniform(1.5, 3.0)))
            warm = rng.uniform(0.0, 0.4)
            rgb = (np.array([0.92, 0.96, 1.0]) * (1 - warm) + np.array([1.0, 0.93, 0.8]) * warm) * rng.uniform(1.0, 3.0)
            lights.append((P((t0 + t1) / 2, (z0 + z1) / 2, o["depth"] + 0.15), rgb * (t1 - t0) * (z1 - z0)))
        else:
            S.quad("opening", o["placement"] + "_view", view, du, dv, sample_material(rng, "wall"), mid + m3 * 0.5,
                   axes=(e3, _UP.copy()))
    return lights


def _run_along_wall(L: _Layout, pieces: list[CatalogPiece], models: list[Model], i: int, t_start: float,
                    z0: float = 0.0, role: str = "kitchen_base") -> list[Placement]:
    out = []
    t = t_start
    for piece, model in zip(pieces, models):
        w, d, h = _size(piece)
        if t + w > L.edges[i][3] - 0.02:
            break
        c, yaw = L.wall_pose(i, t + w / 2, d)
        p = Placement(L.name(role), role, piece.id, (float(c[0]), float(c[1])), yaw, z0, (w, d, h))
        if L.fits(p.footprint(), z0, z0 + h, gap=0.005):
            L.add(p, model=model)
            out.append(p)
            t += w + 0.002
        else:
            t += 0.1
    return out


def _chairs_around(L: _Layout, table: Placement, chairs: tuple, model_of, rng: np.random.Generator,
                   max_n: int) -> None:
    chair = _choose(rng, chairs)
    if chair is None or model_of(chair) is None:
        return
    w, d, h = _size(chair)
    tw, td, _ = table.size
    R = _rot(table.yaw)[:2, :2]
    sides = [((0, 1), tw, td), ((0, -1), tw, td), ((1, 0), td, tw), ((-1, 0), td, tw)]
    n = 0
    for k in rng.permutation(4):
        (sx, sy), along, across = sides[k]
        count = max(1, int((along + 0.1) // (w + 0.15))) if along >= w + 0.05 else 0
        count = min(count, int(rng.integers(1, 3)))
        for j in range(count):
            if n >= max_n:
                return
            off = (j - (count - 1) / 2) * (w + 0.15)
            nrm = np.array([sx, sy], float)
            tang = np.array([-sy, sx], float)
            local = nrm * (across / 2 + 0.04 + d / 2) + tang * off
            c = np.asarray(table.center) + R @ local
            out = R @ nrm
            yaw = math.atan2(-out[1], -out[0]) - math.pi / 2 + float(rng.normal(0, 0.12))  # front (+y) to the table
            p = Placement(L.name("chair"), "chair", chair.id, (float(c[0]), float(c[1])), yaw, 0.0, (w, d, h))
            if L.fits(p.footprint(), 0.0, h, gap=0.01):
                L.add(p, model=model_of(chair))
                n += 1


# what else stands in a room of each type, tried until the floor is covered enough
_FILL = {"bedroom": ("dresser", "bookcase", "armchair", "plant", "wardrobe", "chair"),
         "living": ("bookcase", "dresser", "armchair", "plant", "chair", "floor_lamp"),
         "kitchen": ("dresser", "chair", "plant", "kitchen_base"),
         "office": ("bookcase", "dresser", "plant", "chair", "desk", "wardrobe"),
         "corridor": ("dresser", "bookcase", "plant", "chair", "armchair", "wardrobe")}


@dataclass
class _Furnisher:
    """What placing furniture needs: the layout, the catalogue pieces by role, their models and the room's random
    stream; the placements that several room types share."""

    L: _Layout
    roles: dict
    model_of: Callable[[CatalogPiece], Model | None]
    rng: np.random.Generator

    def pieces(self, role: str) -> tuple:
        """The catalogue pieces of ``role``."""
        return self.roles.get(role, ())

    def u(self) -> float:
        """A uniform draw in [0, 1) from the room's stream."""
        return self.rng.random()

    def wall_piece(self, role: str, fit=None, **kw) -> Placement | None:
        piece = _choose(self.rng, self.pieces(role), fit)
        model = self.model_of(piece) if piece is not None else None
        if model is None:
            return None
        z0 = piece.elevation if role in ("kitchen_upper", "radiator") else 0.0
        p = self.L.against_wall(role, piece.id, _size(piece), z0=z0, **kw)
        if p is not None:
            self.L.add(p, model=model)
        return p

    def table_with_chairs(self, role: str = "table", max_chairs: int = 4) -> Placement | None:
        piece = _choose(self.rng, self.pieces(role))
        model = self.model_of(piece) if piece is not None else None
        if model is None:
            return None
        p = self.L.free_standing(role, piece.id, _size(piece), margin=0.6 + piece.depth / 2)
        if p is not None:
            self.L.add(p, model=model)
            _chairs_around(self.L, p, self.pieces("chair"), self.model_of, self.rng, max_chairs)
        return p

    def desk_with_chair(self) -> Placement | None:
        desk = self.wall_piece("desk") or self.wall_piece("table")
        if desk is not None:
            _chair_at_desk(self.L, desk, self.pieces("chair"), self.model_of, self.rng)
        return desk

    def beside(self, anchor: Placement, piece: CatalogPiece, role: str, c: np.ndarray) -> None:
        """``piece`` at ``c`` (near ``anchor``), turned as ``anchor``, where it fits."""
        q = Placement(self.L.name(role), role, piece.id, (float(c[0]), float(c[1])), anchor.yaw, 0.0, _size(piece))
        if self.L.fits(q.footprint(), 0.0, piece.height):
            self.L.add(q, model=self.model_of(piece))


def _furnish(L: _Layout, roles: dict, room_type: str, model_of, rng: np.random.Generator) -> None:
    """Furniture of the room type, most constrained pieces first, then more until the floor is covered."""
    f = _Furnisher(L, roles, model_of, rng)
    _ROOM_FURNISHERS.get(room_type, _furnish_office)(f)
    _fill_floor(f, room_type)
    if f.u() < 0.6:
        _radiators_under_windows(f)


def _furnish_bedroom(f: _Furnisher) -> None:
    bed = f.wall_piece("bed")
    if bed is not None:
        side = _choose(f.rng, f.pieces("bedside"))
        if side is not None and f.model_of(side) is not None:
            a, e, m, _ = _nearest_wall(f.L, bed)
            for sgn in (-1, 1):
                if f.u() < 0.75:
                    c = np.asarray(bed.center) + (sgn * (bed.size[0] / 2 + side.width / 2 + 0.03)) * e + \
                        m * (side.depth / 2 - bed.size[1] / 2)
                    f.beside(bed, side, "bedside", c)
    for _ in range(int(f.rng.integers(1, 3))):
        f.wall_piece("wardrobe")
    if f.u() < 0.5:
        f.desk_with_chair()


def _furnish_living(f: _Furnisher) -> None:
    sofa = f.wall_piece("sofa")
    if sofa is not None:
        _, _, m, _ = _nearest_wall(f.L, sofa)
        ct = _choose(f.rng, f.pieces("coffee_table"))
        if ct is not None and f.model_of(ct) is not None and f.u() < 0.85:
            f.beside(sofa, ct, "coffee_table", np.asarray(sofa.center) + m * (sofa.size[1] / 2 + 0.4 + ct.depth / 2))
        if f.u() < 0.8:  # a TV unit on the wall facing the sofa
            _tv_on_unit(f, opposite=int(np.argmin([ed[2] @ m for ed in f.L.edges])))
    for _ in range(int(f.rng.integers(1, 3))):
        f.wall_piece("armchair")
    if f.u() < 0.45:
        f.table_with_chairs()


def _tv_on_unit(f: _Furnisher, opposite: int) -> None:
    """A TV unit against wall ``opposite`` and, where one fits on it, a TV."""
    tvu = f.wall_piece("tv_unit", wall=opposite)
    if tvu is None:
        return
    tv = _choose(f.rng, f.pieces("tv"), lambda p: p.width <= tvu.size[0] and p.depth <= tvu.size[1] + 0.05)
    if tv is not None and f.model_of(tv) is not None:
        q = Placement(f.L.name("tv"), "tv", tv.id, tvu.center, tvu.yaw, tvu.z1, _size(tv),
                      support=tvu.name, support_z=tvu.z1, support_clearance=f.L.H - tvu.z1)
        if f.L.fits(q.footprint(), q.z0, q.z1, ignore=(tvu.name,)):
            f.L.add(q, model=f.model_of(tv))


def _furnish_kitchen(f: _Furnisher) -> None:
    walls = np.argsort([-ed[3] for ed in f.L.edges])[: 1 + int(f.u() < 0.5)]  # one or two runs (an L)
    for i in walls:
        if f.L.edges[i][3] < 1.5:
            continue
        base = f.pieces("kitchen_base")
        if not base:
            break
        run = [base[int(f.rng.integers(len(base)))] for _ in range(12)]
        models = [f.model_of(p) for p in run]
        run, models = [p for p, m in zip(run, models) if m is not None], [m for m in models if m is not None]
        placed = _run_along_wall(f.L, run, models, int(i), float(f.rng.uniform(0.02, 0.4)))
        uppers = f.pieces("kitchen_upper")
        cab = _choose(f.rng, uppers, lambda q: "hood" not in q.name.lower())
        hood = _choose(f.rng, uppers, lambda q: "hood" in q.name.lower())
        if placed and (cab or hood) and f.u() < 0.8:  # wall cabinets above the run, a hood above a cooker
            _kitchen_uppers(f, int(i), {q.id: q for q in base}, placed, cab, hood)
    if f.u() < 0.7:
        f.wall_piece("fridge")
    f.table_with_chairs(max_chairs=int(f.rng.integers(2, 5)))


def _kitchen_uppers(f: _Furnisher, i: int, by_id: dict, placed: list[Placement], cab: CatalogPiece | None,
                    hood: CatalogPiece | None) -> None:
    """Wall cabinets ``cab`` above the base units ``placed`` along wall ``i``, a ``hood`` above a cooker."""
    a, e, m, _ = f.L.edges[i]
    z0 = max(placed[0].z1 + 0.55, 1.4)
    for q in placed:
        cooker = re.search(r"cooker|stove|hob", by_id[q.source].name.lower()) is not None
        up = hood if cooker and hood is not None else cab
        if up is None or f.model_of(up) is None or up.width > q.size[0] + 1e-9:
            continue
        t0 = float((np.asarray(q.center) - a) @ e - q.size[0] / 2)
        n_up = int((q.size[0] + 1e-9) // up.width)
        _run_along_wall(f.L, [up] * n_up, [f.model_of(up)] * n_up, i, t0,
                        z0=max(up.elevation, z0) if "hood" not in up.name.lower() else z0 + 0.1, role="kitchen_upper")


def _furnish_corridor(f: _Furnisher) -> None:
    """A few pieces along the walls: sideboards, a bench or armchair, shelves, plants."""
    for role in ("dresser", "bookcase", "plant"):
        if f.u() < 0.6:
            f.wall_piece(role)


def _furnish_office(f: _Furnisher) -> None:
    for _ in range(int(f.rng.integers(2, 5))):
        f.desk_with_chair()
    for _ in range(int(f.rng.integers(1, 3))):
        f.wall_piece("bookcase")
    if f.u() < 0.35:
        f.table_with_chairs(max_chairs=4)


_ROOM_FURNISHERS: dict[str, Callable[[_Furnisher], None]] = {
    "bedroom": _furnish_bedroom, "living": _furnish_living, "kitchen": _furnish_kitchen,
    "corridor": _furnish_corridor, "office": _furnish_office}


def _fill_floor(f: _Furnisher, room_type: str) -> None:
    """More pieces of the room type against the walls until the floor coverage drawn for it (10 failures stop)."""
    target = float(f.rng.uniform(0.05, 0.15)) if room_type == "corridor" else float(f.rng.uniform(0.2, 0.4))
    fails = 0
    while f.L.floor_coverage() < target and fails < 10:
        if f.wall_piece(str(f.rng.choice(_FILL[room_type]))) is None:
            fails += 1


def _radiators_under_windows(f: _Furnisher) -> None:
    rad = _choose(f.rng, f.pieces("radiator"))
    for o in f.L.openings:
        if rad is None or o["role"] != "window" or f.model_of(rad) is None or f.u() < 0.3:
            continue
        t = (o["t0"] + o["t1"]) / 2
        if rad.width < o["t1"] - o["t0"] and 0.12 + rad.height < o["z0"] - 0.03:
            c, yaw = f.L.wall_pose(o["wall"], t, rad.depth, gap=0.04)
            p = Placement(f.L.name("radiator"), "radiator", rad.id, (float(c[0]), float(c[1])), yaw, 0.12, _size(rad))
            if f.L.fits(p.footprint(), p.z0, p.z1, ignore=(o["placement"],)):
                f.L.add(p, model=f.model_of(rad))


def _nearest_wall(L: _Layout, p: Placement):
    c = np.asarray(p.center)
    d = [abs((c - a) @ m) for a, e, m, _ in L.edges]
    return L.edges[int(np.argmin(d))]


def _chair_at_desk(L: _Layout, desk: Placement, chairs: tuple, model_of, rng: np.random.Generator) -> None:
    chair = _choose(rng, chairs)
    if chair is None or model_of(chair) is None:
        return
    R = _rot(desk.yaw)[:2, :2]
    c = np.asarray(desk.center) + R @ np.array([rng.uniform(-0.15, 0.15), desk.size[1] / 2 + 0.05 + chair.depth / 2])
    p = Placement(L.name("chair"), "chair", chair.id, (float(c[0]), float(c[1])),
                  desk.yaw + math.pi + float(rng.normal(0, 0.15)), 0.0, _size(chair))
    if L.fits(p.footprint(), 0.0, chair.height, gap=0.01):
        L.add(p, model=model_of(chair))


# --------------------------------------------------------------------------------------------------
# decor: curtains, pictures, whiteboards, things on the floor
# --------------------------------------------------------------------------------------------------


def _curtains(L: _Layout, rng: np.random.Generator) -> None:
    """Curtains beside some windows, from above the window to the floor or the sill (cloth: non-plane)."""
    for o in L.openings:
        if o["role"] != "window" or rng.random() < 0.55:
            continue
        color = np.clip(sample_material(rng, "fabric").colors[0] * rng.uniform(0.8, 1.3), 0.01, 0.9)
        top = min(o["z1"] + float(rng.uniform(0.05, 0.2)), L.H - 0.06)
        bottom = 0.02 if rng.random() < 0.6 else max(0.02, o["z0"] - 0.1)
        w = float(rng.uniform(0.25, 0.5))
        for t in (o["t0"] - w / 2 - 0.03, o["t1"] + w / 2 + 0.03):
            if t - w / 2 < 0.02 or t + w / 2 > L.edges[o["wall"]][3] - 0.02:
                continue
            mesh = objects.recentre(objects.curtain_mesh(rng, w, top - bottom, color))
            size = tuple(float(v) for v in mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0))
            # beside the window, inside the strip kept clear in front of it (the window model itself is in the wall)
            p = L.against_wall("curtain", "procedural:curtain", size, z0=bottom, wall=o["wall"], t=t,
                               ignore=(o["placement"],))
            if p is not None:
                L.add(p, model=make_model(mesh, "procedural:curtain", planar=False, supports=False))


def _wall_decor(L: _Layout, rng: np.random.Generator, room_type: str) -> None:
    """Framed pictures at eye height above what stands below, a whiteboard in most offices."""
    items = []
    if room_type == "office" and rng.random() < 0.6:
        w = float(rng.uniform(1.0, 2.0))
        items.append(("whiteboard", w, float(rng.uniform(0.8, 1.2)), float(rng.uniform(0.85, 1.0)), 0.02))
    for _ in range(int(rng.integers(1, 5))):
        w = float(rng.uniform(0.25, 1.0))
        h = float(min(1.0, w * rng.uniform(0.6, 1.4)))
        items.append(("picture", w, h, float(rng.uniform(1.25, 1.7)) - h / 2, float(rng.uniform(0.015, 0.04))))
    for role, w, h, z0, d in items:
        frame = float(rng.uniform(0.01, 0.04))
        fcol = np.clip(sample_material(rng, "object").colors[0] * rng.uniform(0.3, 1.0), 0.01, 0.9)
        if role == "whiteboard":
            canvas = _paint(rng, np.full(3, rng.uniform(0.75, 0.88)))
            fcol = np.full(3, rng.uniform(0.4, 0.6))
        else:
            canvas = sample_material(rng, "picture")
        boxes = [((-w / 2, -d / 2, 0), (w / 2, d / 2 - 0.004, h), 0),  # frame
                 ((-w / 2 + frame, d / 2 - 0.004, frame), (w / 2 - frame, d / 2, h - frame), 0, 1)]  # canvas
        mesh = objects.box_mesh(boxes, 2, np.stack([fcol, canvas.colors[0]]))
        p = L.against_wall(role, f"procedural:{role}", (w, d, h), z0=z0, tries=15)
        if p is not None:
            L.add(p, model=make_model(mesh, f"procedural:{role}", planar="boxes", supports=False), force={1: canvas})


def _floor_clutter(L: _Layout, rng: np.random.Generator) -> None:
    """A few things standing on the floor along the walls: bins, boxes, bags."""
    for _ in range(int(rng.integers(0, 4))):
        kind = str(rng.choice(["bin", "box", "bag"]))
        col = np.clip(sample_material(rng, "object").colors[0], 0.01, 0.9)
        if kind == "bin":
            r, h = float(rng.uniform(0.12, 0.18)), float(rng.uniform(0.28, 0.45))
            mesh = objects.cylinder_mesh(r, h, col, hollow=True)
        elif kind == "box":
            w, d, h = rng.uniform(0.3, 0.6), rng.uniform(0.25, 0.5), rng.uniform(0.2, 0.5)
            mesh = objects.box_mesh([((-w / 2, -d / 2, 0), (w / 2, d / 2, h), 0)], 1, col[None])
        else:
            w, d, h = rng.uniform(0.3, 0.45), rng.uniform(0.12, 0.2), rng.uniform(0.25, 0.4)
            mesh = objects.box_mesh([((-w / 2, -d / 2, 0), (w / 2, d / 2, h), 0)], 1, col[None])
        mesh = objects.recentre(mesh)
        size = tuple(float(v) for v in mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0))
        p = L.against_wall(kind, f"procedural:{kind}", size, tries=15)
        if p is not None:
            L.add(p, model=make_model(mesh, f"procedural:{kind}", planar=kind == "bin" or "boxes",
                                      supports=kind == "box"))


# --------------------------------------------------------------------------------------------------
# clutter
# --------------------------------------------------------------------------------------------------


def _inside_triangles(pts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Which points ``[N, 2]`` lie in the union of triangles ``[k, 3, 2]``."""
    a, b, c = tris[:, 0][None], tris[:, 1][None], tris[:, 2][None]
    p = pts[:, None]

    def cross(o, x, y):
        return (x[..., 0] - o[..., 0]) * (y[..., 1] - o[..., 1]) - (x[..., 1] - o[..., 1]) * (y[..., 0] - o[..., 0])

    d1, d2, d3 = cross(a, b, p), cross(b, c, p), cross(c, a, p)
    neg = (d1 < 0) | (d2 < 0) | (d3 < 0)
    pos = (d1 > 0) | (d2 > 0) | (d3 > 0)
    return (~(neg & pos)).any(axis=1)


def _clutter(L: _Layout, supports: list, roles: dict, model_of, rng: np.random.Generator, room_type: str) -> None:
    """Small objects on support surfaces: rows of books on shelf boards, monitors and keyboards on office desks,
    catalogue objects, stacks, boxes, mugs, vases and papers on tables, desks, counters and cabinets."""
    small = roles.get("small", ())
    for support, tri, z, clear, area in supports:
        if z + 0.05 > L.H - 0.1:
            continue
        lo, hi = tri.reshape(-1, 2).min(axis=0), tri.reshape(-1, 2).max(axis=0)
        R = _rot(support.yaw)[:2, :2]
        local = (tri.reshape(-1, 2) - np.asarray(support.center)) @ R
        llo, lhi = local.min(axis=0), local.max(axis=0)
        if support.role in ("bookcase", "wardrobe") and clear < 0.6 and rng.random() < 0.75:
            # a row of books along the board, in the board's frame
            # a margin of 2 cm all round: _fits_on wants the footprint grown by 1 cm on the board
            length = float(lhi[0] - llo[0] - 0.04) * rng.uniform(0.5, 1.0)
            depth = float(lhi[1] - llo[1]) - 0.04
            mesh = objects.books_mesh(rng, length, depth, clear - 0.02) if length > 0.1 and depth > 0.1 else None
            if mesh is not None:
                ext = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
                cx = rng.uniform(llo[0] + 0.02 + length / 2, lhi[0] - 0.02 - length / 2)
                c = np.asarray(support.center) + R @ np.array([cx, (llo[1] + lhi[1]) / 2])
                p = Placement(L.name("books"), "books", "procedural:books", (float(c[0]), float(c[1])), support.yaw, z,
                              (length, depth, float(ext[2])), support=support.name, support_z=z,
                              support_clearance=clear)
                if _fits_on(L, p, tri, support):
                    L.add(p, model=make_model(mesh, "procedural:books", planar="boxes", supports=False))
            continue
        if support.role in ("desk", "table") and (room_type == "office" or rng.random() < 0.25) and rng.random() < 0.8:
            x = float(rng.uniform(llo[0] + 0.3, lhi[0] - 0.3)) if lhi[0] - llo[0] > 0.6 else float(llo[0] + lhi[0]) / 2
            for role, mesh, across in objects.desk_items(rng):
                ext = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
                y = float(llo[1] + (lhi[1] - llo[1]) * across)  # the desk's front (+y) is its user's side
                c = np.asarray(support.center) + R @ np.array([x, y])
                p = Placement(L.name(role), role, f"procedural:{role}", (float(c[0]), float(c[1])),
                              support.yaw + float(rng.normal(0, 0.1)), z, tuple(float(v) for v in ext),
                              support=support.name, support_z=z, support_clearance=clear)
                if _fits_on(L, p, tri, support):
                    L.add(p, model=make_model(mesh, f"procedural:{role}", planar="boxes", supports=False))
        n = int(rng.poisson(min(CLUTTER_MAX, CLUTTER_BASE + CLUTTER_PER_M2 * area)))
        lamp = support.role in ("bedside", "desk", "dresser") and rng.random() < 0.4  # one lamp, on these only
        for j in range(n + lamp):
            mesh = None
            if j == 0 and lamp:
                piece = _choose(rng, roles.get("table_lamp", ()), lambda q, c=clear: q.height < c - 0.01)
                if piece is None or model_of(piece) is None:
                    continue
                model, size, src, role = model_of(piece), _size(piece), piece.id, "lamp"
            elif small and rng.random() < min(0.45, 0.1 * len(small)):  # a small catalogue: its few pieces, less often
                span = float(max(hi - lo)) * 0.9
                counter = support.role in ("kitchen_base", "kitchen_upper")
                # kitchen things (microwaves, kettles, toasters) stand on counters
                piece = _choose(rng, small, lambda q, c=clear, s=span, k=counter: q.height < c - 0.01 and max(
                    q.width, q.depth) < s and (k or q.category.lower() != "kitchen" or max(q.width, q.depth) < 0.2))
                if piece is None or model_of(piece) is None:
                    continue
                model, size, src, role = model_of(piece), _size(piece), piece.id, "object"
            else:
                made = objects.small_object(rng, float(max(hi - lo)) * 0.8, float(max(hi - lo)) * 0.8, clear - 0.01)
                if made is None:
                    continue
                role, mesh = made
                mesh = objects.recentre(mesh)
                ext = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
                model, size, src = None, tuple(float(x) for x in ext), f"procedural:{role}"
            areas = _tri_areas(tri)
            for _try in range(12):
                k = int(rng.choice(len(tri), p=areas / areas.sum()))
                r1, r2 = rng.random(2)
                if r1 + r2 > 1:
                    r1, r2 = 1 - r1, 1 - r2
                c = tri[k, 0] + r1 * (tri[k, 1] - tri[k, 0]) + r2 * (tri[k, 2] - tri[k, 0])
                yaw = support.yaw + (math.pi / 2) * int(rng.integers(4)) + float(rng.normal(0, 0.25))
                p = Placement(L.name(role), role, src, (float(c[0]), float(c[1])), yaw, z, size, support=support.name,
                              support_z=z, support_clearance=clear)
                if _fits_on(L, p, tri, support):
                    if model is None:
                        model = make_model(mesh, src, planar="boxes" if role in BOX_KINDS else True,
                                           supports=False)
                    L.add(p, model=model)
                    break


def _tri_areas(tri: np.ndarray) -> np.ndarray:
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    return 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])) + 1e-12


def _fits_on(L: _Layout, p: Placement, tri: np.ndarray, support: Placement) -> bool:
    """An object on a support: its footprint (grown by 1 cm) inside the support region, under the clearance and the
    ceiling, clear of everything else."""
    if p.size[2] > p.support_clearance - 0.01 or p.z1 > L.H - 0.05:
        return False
    fp = p.footprint(grow=0.01)
    edges = np.concatenate([fp, (fp + np.roll(fp, -1, axis=0)) / 2])
    if not _inside_triangles(edges, tri).all():
        return False
    return L.fits(p.footprint(), p.z0, p.z1, ignore=(support.name,), gap=0.01)


# --------------------------------------------------------------------------------------------------
# baseboards and lights
# --------------------------------------------------------------------------------------------------


def _baseboards(L: _Layout, S: _Surfaces, rng: np.random.Generator) -> None:
    if rng.random() >= 0.6:
        return
    mat = sample_material(rng, "board")
    hb, proud = float(rng.uniform(0.06, 0.12)), float(rng.uniform(0.01, 0.02))
    for i, (a, e, m, Lw) in enumerate(L.edges):
        cuts = sorted((b0, b1) for b0, b1, c0, _ in L.wall_items[i] if c0 < hb)
        t = 0.0
        for b0, b1 in cuts + [(Lw, Lw)]:
            if b0 - t > 0.2:
                S.quad("baseboard", f"baseboard_{i}", [*(a + e * t + m * proud), 0.0], [*(e * (b0 - t)), 0.0],
                       [0.0, 0.0, hb], mat, np.array([*(a + e * (t + b0) / 2 + m), hb / 2]),
                       axes=(np.array([e[0], e[1], 0.0]), _UP.copy()))
            t = max(t, b1)


def _lights(L: _Layout, roles: dict, model_of, rng: np.random.Generator,
            window_lights: list) -> tuple[np.ndarray, np.ndarray]:
    """1-3 ceiling lights (sometimes under a catalogue pendant lamp), the windows' daylight."""
    poly, H = L.poly, L.H
    n = int(rng.integers(1, 4))
    lights, rgbs = [], []
    lamps = roles.get("lamp", ())
    daylight = len(window_lights) > 0 and rng.random() < 0.7  # daytime: windows bright, lamps dimmer
    scale = rng.uniform(0.4, 0.9) if daylight else 1.0
    tries = 0
    while len(lights) < n and tries < 200:
        tries += 1
        p = rng.uniform(poly.min(axis=0), poly.max(axis=0))
        if not (point_in_polygon(p[None], poly)[0] and polygon_edge_distance(p[None], poly)[0] > 0.5):
            continue
        z = H - rng.uniform(0.15, 0.5)
        lamp = _choose(rng, lamps) if lamps and rng.random() < 0.5 else None
        if lamp is not None and lamp.height < H - 1.9 and model_of(lamp) is not None:
            q = Placement(L.name("lamp"), "lamp", lamp.id, (float(p[0]), float(p[1])),
                          float(rng.uniform(-np.pi, np.pi)), H - lamp.height, _size(lamp))
            if L.fits(q.footprint(), q.z0, H - 0.06):
                L.add(q, model=model_of(lamp))
                z = H - lamp.height - 0.05  # the bulb just under the shade, which would shadow all else
        lights.append([p[0], p[1], z])
        warm = rng.uniform(0, 1)
        tint = np.array([1.0, 0.86, 0.68]) * warm + np.array([0.9, 0.95, 1.0]) * (1 - warm)
        rgbs.append(tint * rng.uniform(1.5, 4.0) / n * scale)
    for pos, rgb in window_lights:
        lights.append(list(pos))
        rgbs.append(rgb * (1.0 if daylight else 0.15))
    return np.array(lights, float), np.array(rgbs, float)


# --------------------------------------------------------------------------------------------------
# styles
# --------------------------------------------------------------------------------------------------

STYLES = options.STYLES


def resolve_style(style: options.Style = "auto", assets=None) -> tuple[str, Catalog | None]:
    """``(style, catalogue)`` to build rooms with: ``procedural`` (scenes.make_room, no catalogue), ``catalogue``
    (furnished rooms; ``FileNotFoundError`` when no catalogue is found) or ``auto`` (catalogue when one is
    installed, else procedural with one warning; see ``assets.find_catalog``)."""
    from seqplanes.synth.assets import find_catalog

    if style not in STYLES:
        raise ValueError(f"style must be one of {', '.join(STYLES)}, got {style!r}")
    if style == "procedural":
        return "procedural", None
    if style == "catalogue":
        return "catalogue", find_catalog(assets, required=True)
    cat = find_catalog(assets)
    return ("catalogue", cat) if cat is not None else ("procedural", None)


def build_room(seed: int, style: str = "procedural", catalog: Catalog | None = None) -> Room:
    """The room of ``seed`` in a resolved style (``procedural`` or ``catalogue``)."""
    if style == "procedural":
        from seqplanes.synth.scenes import make_room

        return make_room(seed)
    if style == "catalogue":
        if catalog is None:
            raise ValueError("the catalogue style needs a catalogue (resolve_style finds one)")
        return make_furnished_room(seed, catalog)
    raise ValueError(f"style must be 'procedural' or 'catalogue' here, got {style!r}")
