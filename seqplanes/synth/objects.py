"""Meshes to place in rooms: catalogue models and objects made here (boxes, books, cylinders, curtains, monitors),
each with its planar regions (the planes of its ground truth, ``synth/planar.py``) and its support surfaces (where
smaller things can stand). Model frame as in ``synth/assets.py``: metres, x width, y depth with the front at +y,
z up, the box ``[-w/2, w/2] x [-d/2, d/2] x [0, h]``.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from dataclasses import dataclass

import numpy as np

from seqplanes.synth.assets import Catalog, CatalogPiece, ObjMaterial, PieceMesh, source_version
from seqplanes.synth.materials import sample_material
from seqplanes.synth.planar import PlanarRegions, face_normals_areas, planar_regions

MIN_PLANE_AREA = 0.02  # m^2: coplanar regions of a mesh smaller than this are non-plane
UV_TEXTURE_PX = 128  # longer side a model's texture image is kept at (mip level 0)


@dataclass(frozen=True)
class UvTexture:
    """A textured material's image as a modulation of the material's albedo: the image divided by its mean colour
    (mean 1, so a placed copy keeps its jittered albedo on average and gains the image's pattern), as mip levels
    ``[h, w, 3]`` float16, finest first, each half the previous (2x2 box filter). Texture coordinates wrap."""

    levels: tuple[np.ndarray, ...]

    @classmethod
    def from_image(cls, linear_rgb: np.ndarray, max_px: int = UV_TEXTURE_PX) -> UvTexture:
        """From a linear RGB image ``[h, w, 3]`` (any size: resized so its longer side is at most ``max_px``)."""
        img = np.asarray(linear_rgb, np.float32)
        h, w = img.shape[:2]
        f = max(1, int(np.ceil(max(h, w) / max_px)))
        if f > 1:  # box-average f x f blocks (crop to a multiple of f first)
            img = img[: h // f * f, : w // f * f].reshape(h // f, f, w // f, f, 3).mean(axis=(1, 3))
        mod = img / np.maximum(img.reshape(-1, 3).mean(axis=0), 1e-4)
        levels = [np.clip(mod, 0.0, 8.0)]
        while min(levels[-1].shape[:2]) >= 2:
            a = levels[-1]
            a = a[: a.shape[0] // 2 * 2, : a.shape[1] // 2 * 2]
            levels.append(a.reshape(a.shape[0] // 2, 2, a.shape[1] // 2, 2, 3).mean(axis=(1, 3)))
        return cls(tuple(x.astype(np.float16) for x in levels))

    def sample(self, uv: np.ndarray, texels_per_px: np.ndarray) -> np.ndarray:
        """``[N, 3]`` float32 modulation at texture coordinates ``uv [N, 2]`` (u right, v up, wrapping), bilinear on
        the mip level whose texel matches the pixel's footprint (``texels_per_px [N]``: level-0 texels one pixel
        spans)."""
        uv = np.asarray(uv, np.float64)
        lvl = np.clip(np.floor(np.log2(np.maximum(texels_per_px, 1.0)) + 0.5), 0, len(self.levels) - 1).astype(int)
        out = np.empty((len(uv), 3), np.float32)
        for k in np.unique(lvl):
            sel = np.flatnonzero(lvl == k)
            img = self.levels[k]
            h, w = img.shape[:2]
            x = np.mod(uv[sel, 0], 1.0) * w - 0.5
            y = np.mod(1.0 - uv[sel, 1], 1.0) * h - 0.5  # OBJ's v points up, image rows down
            x0, y0 = np.floor(x), np.floor(y)
            fx, fy = (x - x0)[:, None], (y - y0)[:, None]
            x0, y0 = x0.astype(int) % w, y0.astype(int) % h
            x1, y1 = (x0 + 1) % w, (y0 + 1) % h
            out[sel] = ((1 - fy) * ((1 - fx) * img[y0, x0] + fx * img[y0, x1])
                        + fy * ((1 - fx) * img[y1, x0] + fx * img[y1, x1]))
        return out


@dataclass(frozen=True)
class Support:
    """A horizontal, upward-facing planar region of a model (a table top, a shelf board), in the model frame."""

    triangles: np.ndarray  # [k, 3, 2] x, y of its triangles
    z: float  # height
    clearance: float  # free height above it (ray cast to the next surface of the model; capped at 2 m)
    area: float


@dataclass(frozen=True)
class Model:
    """A mesh ready to place: glass removed, planar regions, supports, per-material albedo and planar area."""

    mesh: PieceMesh
    regions: PlanarRegions
    supports: tuple[Support, ...]
    albedo: np.ndarray  # [M, 3] linear albedo per material (a textured material: its image's mean colour)
    plane_area: np.ndarray  # [M] square metres of planar regions drawn with each material
    source: str  # catalogue id or "procedural:<what>"
    textures: tuple = ()  # [M] UvTexture of each textured material with uv coordinates, else None (empty: none)


def _supports(mesh: PieceMesh, regions: PlanarRegions) -> tuple[Support, ...]:
    import open3d as o3d

    up = np.flatnonzero((regions.normals[:, 2] > 0.995) & (regions.areas >= 0.03) & (regions.offsets > 0.15))
    if up.size == 0:
        return ()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    out = []
    V, T = mesh.vertices, mesh.triangles
    for r in up:
        tris = V[T[regions.labels == r]]  # [k, 3, 3]
        z = float(regions.offsets[r] / regions.normals[r, 2])
        # sample points: centroids and points halfway to each corner
        c = tris.mean(axis=1, keepdims=True)
        pts = np.concatenate([c, (tris + c) / 2], axis=1).reshape(-1, 3)
        rays = np.concatenate([pts + [0, 0, 1e-3], np.tile([0.0, 0.0, 1.0], (len(pts), 1))], axis=1)
        t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        clear = float(np.minimum(np.min(t), 2.0))
        if clear < 0.08:
            continue
        out.append(Support(triangles=tris[:, :, :2].copy(), z=z, clearance=clear, area=float(regions.areas[r])))
    return tuple(out)


def make_model(mesh: PieceMesh, source: str, albedo: np.ndarray | None = None, planar: bool | str = True,
               supports: bool = True, textures: tuple = ()) -> Model:
    """A :class:`Model` of a mesh (glass triangles dropped); ``albedo [M, 3]`` overrides the materials' colours.
    ``planar=False``: no planes at all (cloth, whose flat-ish facets are not planes); ``"boxes"``: a mesh of
    ``box_mesh``, each quad its own plane when large enough (no clustering needed); ``supports=False``: no
    support surfaces (small objects nothing stands on)."""
    keep = ~mesh.glass
    if not keep.all():
        mesh = mesh.subset(keep)
    if planar == "boxes":  # made of box_mesh quads: each quad (two triangles) is one flat face
        _, areas = face_normals_areas(mesh.vertices, mesh.triangles)
        quad = np.arange(len(mesh.triangles)) // 2
        qa = np.bincount(quad, weights=areas)
        big = np.flatnonzero(qa >= MIN_PLANE_AREA)
        big = big[np.argsort(-qa[big], kind="stable")]
        remap = np.full(len(qa), -1, np.int64)
        remap[big] = np.arange(len(big))
        labels = remap[quad]
        n, _ = face_normals_areas(mesh.vertices, mesh.triangles[2 * big])
        regions = PlanarRegions(labels, n, np.einsum("ij,ij->i", n, mesh.vertices[mesh.triangles[2 * big, 0]]),
                                qa[big])
    elif planar:
        regions = planar_regions(mesh.vertices, mesh.triangles, min_area=MIN_PLANE_AREA)
    else:
        regions = PlanarRegions(np.full(len(mesh.triangles), -1, np.int64), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
    if albedo is None:
        albedo = np.stack([m.diffuse for m in mesh.materials]).astype(np.float64)
    _, areas = face_normals_areas(mesh.vertices, mesh.triangles)
    planar = regions.labels >= 0
    plane_area = np.bincount(mesh.tri_material[planar], weights=areas[planar], minlength=len(mesh.materials))
    return Model(mesh=mesh, regions=regions, supports=_supports(mesh, regions) if supports else (),
                 albedo=np.asarray(albedo), plane_area=plane_area, source=source, textures=tuple(textures))


@functools.lru_cache(maxsize=1)
def _model_code_version() -> str:
    """The code that turns a catalogue piece into a :class:`Model` (reader, planes, this module)."""
    from seqplanes.synth import assets, planar

    return source_version(assets, planar, sys.modules[__name__])


def catalog_model(catalog: Catalog, piece: CatalogPiece) -> Model | None:
    """The :class:`Model` of a catalogue piece, None when its model cannot be read; cached in memory and on disk
    (``Catalog.persisted``: made once per machine, not once per process)."""
    def make():
        try:
            mesh = catalog.mesh(piece)
        except (ValueError, KeyError, OSError, IndexError):
            return None
        albedo = np.stack([catalog.mean_color(piece.archive, m.texture) * np.maximum(m.diffuse, 0.2) / 0.8
                           if m.texture else m.diffuse for m in mesh.materials])
        return make_model(mesh, piece.id, np.clip(albedo, 0.0, 1.0), textures=_uv_textures(catalog, piece, mesh))

    return catalog.persisted(piece.archive, ("model", piece.archive, piece.id), make, _model_code_version())


def _uv_textures(catalog: Catalog, piece: CatalogPiece, mesh: PieceMesh) -> tuple:
    """``[M]`` :class:`UvTexture` per material whose image can be read and whose triangles have texture
    coordinates (else None); empty when the mesh has none."""
    if mesh.corner_uv is None:
        return ()
    has_uv = np.isfinite(mesh.corner_uv).all(axis=(1, 2))
    out = []
    for k, m in enumerate(mesh.materials):
        tex = None
        if m.texture and has_uv[mesh.tri_material == k].any():
            try:
                tex = UvTexture.from_image(catalog.texture_image(piece.archive, m.texture))
            except (KeyError, OSError, ValueError):
                tex = None
        out.append(tex)
    return tuple(out) if any(t is not None for t in out) else ()


def box_mesh(boxes: list[tuple], n_materials: int, colors: np.ndarray, bottoms: bool = False) -> PieceMesh:
    """Axis-aligned boxes ``(lo [3], hi [3], material[, front material])`` as one mesh (outward windings; no
    bottoms unless asked); the optional front material is the +y face's (a picture's canvas, a screen)."""
    V, T, M = [], [], []
    quads = [((0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)),  # top
             ((0, 0, 0), (1, 0, 0), (1, 0, 1), (0, 0, 1)),  # -y
             ((1, 1, 0), (0, 1, 0), (0, 1, 1), (1, 1, 1)),  # +y
             ((0, 1, 0), (0, 0, 0), (0, 0, 1), (0, 1, 1)),  # -x
             ((1, 0, 0), (1, 1, 0), (1, 1, 1), (1, 0, 1))]  # +x
    if bottoms:
        quads.append(((0, 1, 0), (1, 1, 0), (1, 0, 0), (0, 0, 0)))
    for box in boxes:
        lo, hi, mat = np.asarray(box[0], float), np.asarray(box[1], float), box[2]
        front = box[3] if len(box) > 3 else mat
        for f, q in enumerate(quads):
            base = len(V)
            V += [lo + (hi - lo) * np.array(c, float) for c in q]
            T += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
            M += [front, front] if f == 2 else [mat, mat]
    nT = len(T)
    mats = tuple(ObjMaterial(name=f"m{k}", diffuse=np.asarray(colors[k], np.float32)) for k in range(n_materials))
    return PieceMesh(vertices=np.asarray(V), triangles=np.asarray(T, np.int64), tri_material=np.asarray(M, np.int64),
                     tri_group=np.zeros(nT, np.int64), corner_normals=np.full((nT, 3, 3), np.nan, np.float32),
                     corner_uv=None, materials=mats, groups=("",))


def cylinder_mesh(radius: float, height: float, color: np.ndarray, n: int = 20, hollow: bool = False) -> PieceMesh:
    """A vertical cylinder (mug, vase, bin) with smooth side normals and a top cap (or an open top)."""
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(az), np.sin(az)], -1) * radius
    V = np.concatenate([np.c_[ring, np.zeros(n)], np.c_[ring, np.full(n, height)], [[0.0, 0.0, height]]])
    T = [(k, (k + 1) % n, n + (k + 1) % n) for k in range(n)] + [(k, n + (k + 1) % n, n + k) for k in range(n)]
    if not hollow:
        T += [(2 * n, n + k, n + (k + 1) % n) for k in range(n)]
    T = np.asarray(T, np.int64)
    N = np.full((len(T), 3, 3), np.nan, np.float32)
    side = np.c_[np.cos(az), np.sin(az), np.zeros(n)].astype(np.float32)
    for k in range(n):
        N[k] = side[[k, (k + 1) % n, (k + 1) % n]]
        N[n + k] = side[[k, (k + 1) % n, k]]
    mats = (ObjMaterial(name="m0", diffuse=np.asarray(color, np.float32)),)
    return PieceMesh(vertices=V, triangles=T, tri_material=np.zeros(len(T), np.int64), tri_group=np.zeros(len(T),
                     np.int64), corner_normals=N, corner_uv=None, materials=mats, groups=("",))


def curtain_mesh(rng: np.random.Generator, width: float, height: float, color: np.ndarray) -> PieceMesh:
    """A hanging curtain: a sheet folded in vertical waves (smooth normals), centred on its box, front +y."""
    n = 48
    x = np.linspace(-width / 2, width / 2, n)
    period = width / max(2, round(width / float(rng.uniform(0.1, 0.16))))
    amp = float(rng.uniform(0.015, 0.035))
    y = amp * np.sin(2 * np.pi * (x + width / 2) / period)
    dy = amp * 2 * np.pi / period * np.cos(2 * np.pi * (x + width / 2) / period)
    V = np.concatenate([np.c_[x, y, np.zeros(n)], np.c_[x, y, np.full(n, height)]])
    T = [(k, k + 1, n + k + 1) for k in range(n - 1)] + [(k, n + k + 1, n + k) for k in range(n - 1)]
    T = np.asarray(T, np.int64)
    nrm = np.c_[-dy, np.ones(n), np.zeros(n)]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.concatenate([nrm, nrm]).astype(np.float32)
    return PieceMesh(vertices=V, triangles=T, tri_material=np.zeros(len(T), np.int64),
                     tri_group=np.zeros(len(T), np.int64), corner_normals=nrm[T], corner_uv=None,
                     materials=(ObjMaterial(name="curtain", diffuse=np.asarray(color, np.float32)),), groups=("",))


def books_mesh(rng: np.random.Generator, length: float, depth: float, max_h: float) -> PieceMesh | None:
    """A row of upright books along x (``length`` long, at most ``depth`` deep and ``max_h`` tall)."""
    boxes, colors = [], []
    x = -length / 2
    while True:
        t = float(rng.uniform(0.015, 0.05))
        if x + t > length / 2:
            break
        if rng.random() < 0.08:  # a gap in the row
            x += float(rng.uniform(0.03, 0.12))
            continue
        h = float(rng.uniform(0.14, max(0.15, min(0.33, max_h))))
        h = min(h, max_h)
        d = float(rng.uniform(0.11, max(0.12, min(0.24, depth))))
        d = min(d, depth)
        k = len(colors)
        boxes.append(((x, depth / 2 - d, 0.0), (x + t, depth / 2, h), k))
        colors.append(sample_material(rng, "object").colors[0] * rng.uniform(0.5, 1.1))
        x += t + 0.001
    if not boxes:
        return None
    return box_mesh(boxes, len(colors), np.clip(np.array(colors), 0.01, 0.9))


def _on_top(base: PieceMesh, top: PieceMesh, dz: float) -> PieceMesh:
    """One mesh of ``base`` and ``top`` raised by ``dz`` (a bottle's neck on its body), materials kept apart; both
    use the same groups (one unnamed group, as ``cylinder_mesh`` makes)."""
    m = len(base.materials)
    return PieceMesh(vertices=np.concatenate([base.vertices, top.vertices + [0.0, 0.0, dz]]),
                     triangles=np.concatenate([base.triangles, top.triangles + len(base.vertices)]),
                     tri_material=np.concatenate([base.tri_material, top.tri_material + m]),
                     tri_group=np.concatenate([base.tri_group, top.tri_group]),
                     corner_normals=np.concatenate([base.corner_normals, top.corner_normals]), corner_uv=None,
                     materials=base.materials + tuple(dataclasses.replace(x, name=f"m{m + i}")
                                                      for i, x in enumerate(top.materials)), groups=base.groups)


SMALL_KINDS = ("stack", "box", "mug", "vase", "papers", "bottle", "can", "cube")
BOX_KINDS = ("stack", "box", "papers", "cube")  # made of boxes: their planes are the boxes' faces (make_model planar)
_SMALL_P = (0.22, 0.14, 0.14, 0.1, 0.12, 0.14, 0.08, 0.06)


def small_object(rng: np.random.Generator, max_w: float, max_d: float, max_h: float):
    """(role, mesh) of a small object made here: a stack of books, a box, a mug or vase, papers, a bottle (body,
    shoulder and neck), a can, a small cube (dice, a toy, a tissue box)."""
    kind = str(rng.choice(SMALL_KINDS, p=_SMALL_P))
    col = lambda: np.clip(sample_material(rng, "object").colors[0], 0.01, 0.9)  # noqa: E731
    if kind == "stack":
        n = int(rng.integers(2, 6))
        boxes, colors, z = [], [], 0.0
        w0, d0 = float(rng.uniform(0.15, 0.3)), float(rng.uniform(0.2, 0.3))
        for k in range(n):
            t = float(rng.uniform(0.015, 0.05))
            w, d = w0 * rng.uniform(0.8, 1.0), d0 * rng.uniform(0.8, 1.0)
            boxes.append(((-w / 2, -d / 2, z), (w / 2, d / 2, z + t), k))
            colors.append(col())
            z += t
        mesh = box_mesh(boxes, n, np.array(colors))
    elif kind == "box":
        w, d, h = rng.uniform(0.15, 0.5), rng.uniform(0.15, 0.4), rng.uniform(0.08, 0.35)
        mesh = box_mesh([((-w / 2, -d / 2, 0), (w / 2, d / 2, h), 0)], 1, col()[None])
    elif kind == "bottle":
        r, h = float(rng.uniform(0.03, 0.045)), float(rng.uniform(0.16, 0.26))
        body = cylinder_mesh(r, h, col())
        shoulder_h = 0.025
        shoulder = cylinder_mesh(r * 0.6, shoulder_h, col())
        neck = cylinder_mesh(float(rng.uniform(0.011, 0.015)), float(rng.uniform(0.05, 0.09)), col())
        mesh = _on_top(_on_top(body, shoulder, h), neck, h + shoulder_h)
    elif kind == "can":
        mesh = cylinder_mesh(float(rng.uniform(0.03, 0.04)), float(rng.uniform(0.1, 0.16)), col())
    elif kind == "cube":
        a = float(rng.uniform(0.05, 0.15))
        mesh = box_mesh([((-a / 2, -a / 2, 0), (a / 2, a / 2, a * rng.uniform(0.8, 1.2)), 0)], 1, col()[None])
    elif kind == "papers":
        w, d = rng.uniform(0.2, 0.32), rng.uniform(0.28, 0.4)
        c = np.full(3, rng.uniform(0.6, 0.85))
        mesh = box_mesh([((-w / 2, -d / 2, 0), (w / 2, d / 2, float(rng.uniform(0.002, 0.02))), 0)], 1, c[None])
    else:
        r = rng.uniform(0.035, 0.05) if kind == "mug" else rng.uniform(0.05, 0.1)
        h = rng.uniform(0.08, 0.12) if kind == "mug" else rng.uniform(0.15, 0.35)
        mesh = cylinder_mesh(float(r), float(h), col(), hollow=kind == "vase")
    ext = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
    if ext[0] > max_w or ext[1] > max_d or ext[2] > max_h:
        return None
    return kind, mesh


def desk_items(rng: np.random.Generator) -> list[tuple[str, PieceMesh, float]]:
    """A monitor (stand, neck, screen) and a keyboard, with where they go across the desk (0 back, 1 front)."""
    sw, sh = float(rng.uniform(0.45, 0.62)), float(rng.uniform(0.28, 0.38))
    neck = float(rng.uniform(0.08, 0.15))
    dark = np.full(3, rng.uniform(0.01, 0.05))
    body = np.full(3, rng.uniform(0.02, 0.5))
    monitor = box_mesh([((-0.11, -0.09, 0.0), (0.11, 0.09, 0.012), 0),
                         ((-0.025, -0.03, 0.012), (0.025, -0.01, neck + 0.05), 0),
                         ((-sw / 2, -0.01, neck), (sw / 2, 0.02, neck + sh), 0, 1)], 2, np.stack([body, dark]))
    kw = float(rng.uniform(0.36, 0.46))
    keyboard = box_mesh([((-kw / 2, -0.07, 0.0), (kw / 2, 0.07, 0.02), 0)], 1, body[None] * rng.uniform(0.5, 2.0))
    return [("monitor", recentre(monitor), 0.2), ("keyboard", recentre(keyboard), 0.65)]


def recentre(mesh: PieceMesh) -> PieceMesh:
    """A made mesh moved onto its box like a catalogue model: centred in x and y, bottom at z = 0."""
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    shift = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
    return PieceMesh(vertices=mesh.vertices - shift, triangles=mesh.triangles, tri_material=mesh.tri_material,
                     tri_group=mesh.tri_group, corner_normals=mesh.corner_normals, corner_uv=mesh.corner_uv,
                     materials=mesh.materials, groups=mesh.groups)
