"""Textures of the plane tracks from the frames that see them, packed into one atlas image per scene.

Each track with a mesh gets a texture in its plane's own 2D frame (``extents.plane_basis``, turned in the plane to the
mesh's minimum-area bounding rectangle): that rectangle, sampled at a texel density (pixels per metre, or per scene
unit) of ``oversample`` times what the best observing frame resolves (``f / distance``), at most ``max_px_per_m``. A
texel centre is a point on the plane; it is projected into every frame that observes the track, the image is sampled
bilinearly there, and the texel keeps a blend of its best ``views`` samples by a score of the view
(:func:`view_weights`: ``cos(view angle) / distance``, the frame's sharpness against its neighbours, and a feather
towards the image border), skipping frames where a mesh of the scene lies in front of the texel (a z-test against
the depth of the meshes rendered into the frame) and counting a tenth those whose own segmentation holds another
plane there. The blend weights ``w_j - w_(views+1)`` fall to zero as a frame leaves the best ``views``, so the
choice of frames changes without seams. Texels no frame saw take the colour of the nearest texel that one did (or
the track's mean colour). The rectangles are shelf-packed into one atlas of at most ``max_size`` x ``max_size`` (the
density of all planes is lowered together until they fit); each vertex gets its texture coordinates in the atlas.

The frames are read once each, in order (``images[i]`` decodes frame ``i``); memory is ~32 bytes per texel.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from seqplanes import geometry, parallel, validate
from seqplanes.errors import InputError
from seqplanes.fusion.extents import plane_basis
from seqplanes.progress import Progress, no_progress
from seqplanes.types import FrameSummary, PlaneTrack, TextureAtlas

VISIBILITY = ("labels", "depth", "both", "none")
LABEL_MISS = 0.1  # visibility "both": a frame whose segment holds another plane at a texel counts this much
SHARPNESS_WINDOW = 5  # a frame's sharpness is judged against the median of itself and the 4 frames before it


@dataclass(frozen=True)
class TextureOptions:
    """Options of :func:`texture_planes` (``ReconstructOptions.texture``)."""

    enabled: bool = True
    max_size: int = 4096  # the atlas is at most max_size x max_size pixels
    max_px_per_m: float = 200.0  # texel density cap (texels per metre, or per unit of the scene)
    # texels per pixel of the best view (f / distance of the nearest observing camera to the chart's centre): sampling
    # the frames finer than they resolve keeps the texture from blurring them twice (rendered-back error of the box
    # room at 320x240: 2.10 at 1x, 1.72 at 1.5x, 1.56 at 2x, 1.53 at 3x)
    oversample: float = 1.5
    max_plane_px: int = 2048  # a plane's texture is at most this many texels on a side
    views: int = 3  # frames blended per texel
    # which frames see a texel: "both" (no mesh of the scene in front of it, a z-test, and a frame whose own
    # segmentation holds another plane there counts a tenth), "depth" (the z-test only), "labels" (the segmentation
    # only), "none" (every frame); "labels" and "both" need the frame summaries (else the z-test). Measured on novel
    # views (docs/architecture.md, Textured planes): within 1-4% of the best of the four on the network's scenes,
    # 6% of it on exact planes, and the furniture's legs stay off the floor (the z-test alone paints them on it)
    visibility: str = "both"
    visibility_scale: float = 0.5  # resolution of the label and depth maps, relative to the images
    padding: int = 2  # texels around each plane's rectangle (so mipmaps and bilinear lookups do not bleed)
    # the charts are filled in this many groups at once, each in a forked process that this one feeds the frames and
    # visibility maps (0: one per CPU core, at most 4; seqplanes/parallel.py); the atlas does not depend on it
    workers: int = 0

    def __post_init__(self):
        validate.flag(self.enabled, "option texture.enabled")
        if self.visibility not in VISIBILITY:
            raise InputError(f"option texture.visibility must be one of {', '.join(VISIBILITY)}, got "
                             f"{self.visibility!r}")
        validate.integer(self.max_size, "`texture.max_size`", low=16, high=16384)
        validate.integer(self.max_plane_px, "option texture.max_plane_px", low=1)
        validate.integer(self.views, "option texture.views", low=1, high=8)
        validate.integer(self.padding, "option texture.padding", low=0, high=16)
        validate.integer(self.workers, "option texture.workers", low=0)
        validate.number(self.max_px_per_m, "option texture.max_px_per_m", low=0, low_open=True)
        validate.number(self.oversample, "option texture.oversample", low=0, low_open=True)
        validate.number(self.visibility_scale, "option texture.visibility_scale", low=0, high=1, low_open=True)


@dataclass(frozen=True)
class TextureReport:
    """What :func:`texture_planes` did (scene.json ``info.texture``)."""

    planes: int  # tracks with a texture
    atlas: tuple[int, int]  # (width, height) of the atlas
    texels: int  # texels inside the planes' meshes
    seen: float  # share of them that a frame saw (the rest copy their nearest seen texel)
    visibility: str  # how the frames that see a texel were told (TextureOptions.visibility, as it ran)
    px_per_m_median: float  # median texel density over the planes
    fill: float  # share of the atlas's pixels that lie on a plane's mesh
    scale: float  # how much the densities were lowered to fit the atlas (1: not at all)
    frames: int  # frames read
    seconds: float


@dataclass
class _Chart:
    """One track's texture while it is being filled."""

    index: int  # position of the track in the list
    basis: tuple[np.ndarray, np.ndarray, np.ndarray]  # (origin, e1, e2) of plane_basis
    lo: np.ndarray  # [2] plane coordinates of the rectangle's corner
    size_m: np.ndarray  # [2] extent of the mesh in the plane
    native: float  # pixels per unit the best frame resolves
    density: float = 0.0  # texels per unit
    shape: tuple[int, int] = (0, 0)  # (h, w) texels, padding included
    at: tuple[int, int] = (0, 0)  # (x, y) of the rectangle in the atlas
    cells: np.ndarray | None = None  # [T] flat texel indices that are sampled
    rows: np.ndarray | None = None  # [T] float32 their rows and columns
    cols: np.ndarray | None = None
    inside: np.ndarray | None = None  # [h, w] bool: texel centre on the mesh
    samples: np.ndarray | None = None  # [T, views + 1] uint64 (_pack: weight and colour), rows sorted descending
    tile: np.ndarray | None = None  # [T] the tile (TILE x TILE texels) of each sampled texel
    tile_corners: np.ndarray | None = None  # [2, 4 * tiles] float32 (col, row) of each tile's square's corners
    frames: dict[int, list[int]] = field(default_factory=dict)  # frame -> the track's planes of it (observations)
    pad: int = 0  # texels of padding around the rectangle
    part: np.ndarray | None = None  # a part of a chart split between workers: its cells' positions among the whole
    # chart's cells (None: a whole chart)


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image (higher: sharper)."""
    grey = np.asarray(image, dtype=np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    lap = grey[1:-1, :-2] + grey[1:-1, 2:] + grey[:-2, 1:-1] + grey[2:, 1:-1] - 4 * grey[1:-1, 1:-1]
    return float(lap.var())


def sharpness_factor(value: float, recent: Sequence[float]) -> float:
    """A frame's weight for its sharpness: 1 when it is as sharp as the median of ``recent`` frames (itself included),
    falling with the square of the ratio when it is blurrier (a blurred frame of a video loses to its neighbours)."""
    ref = float(np.median(recent)) if len(recent) else value
    if ref <= 0:
        return 1.0
    return float(np.clip(value / ref, 0.1, 1.0) ** 2)


def view_weights(X_cam: np.ndarray, d_cam: float, uv: np.ndarray, width: int, height: int,
                 feather_px: float) -> np.ndarray:
    """``[T]`` score of a view of texels at camera-frame points ``X_cam [3, T]`` on a plane at distance ``d_cam`` from
    the camera, seen at pixels ``uv [2, T]``: ``cos(view angle) / distance = d_cam / |X|^2``, times a ramp from 0 at
    the image border to 1 at ``feather_px`` inside it (0 outside the image or behind the camera)."""
    r2 = np.einsum("it,it->t", X_cam, X_cam)
    border = np.minimum(np.minimum(uv[0], width - uv[0]), np.minimum(uv[1], height - uv[1]))
    ramp = np.clip(border / feather_px, 0.0, 1.0)
    w = np.where((X_cam[2] > 1e-6) & (r2 > 0), abs(d_cam) / np.maximum(r2, 1e-12), 0.0) * ramp
    return np.nan_to_num(w, nan=0.0).astype(np.float32)


def blend(weights: np.ndarray, colors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb [T, 3] float, seen [T] bool)`` of texels with their best ``k + 1`` samples (``weights [k + 1, T]``
    sorted descending, ``colors [k + 1, T, 3]``): the best ``k`` blended with weights ``w_j - w_k`` (continuous as
    frames enter and leave the best ``k``; plain ``w_j`` where they tie)."""
    k = len(weights) - 1
    w = weights[:k] - weights[k:]
    total = w.sum(0)
    tie = (total <= 1e-9 * np.maximum(weights[0], 1e-30)) & (weights[0] > 0)
    w = np.where(tie[None], weights[:k], w)
    total = w.sum(0)
    seen = total > 0
    rgb = np.einsum("kt,ktc->tc", w, colors[:k].astype(np.float32)) / np.maximum(total, 1e-30)[:, None]
    return rgb, seen


def shelf_pack(sizes: Sequence[tuple[int, int]], width: int) -> tuple[list[tuple[int, int]], int]:
    """``(positions, height)``: rectangles ``(w, h)`` placed in shelves of an atlas ``width`` wide (tallest first,
    left to right, a new shelf when a row is full); ``positions[i]`` is the ``(x, y)`` of rectangle ``i``."""
    order = sorted(range(len(sizes)), key=lambda i: (-sizes[i][1], -sizes[i][0]))
    positions = [(0, 0)] * len(sizes)
    x = y = shelf = 0
    for i in order:
        w, h = sizes[i]
        if w > width:
            raise ValueError(f"rectangle {w} wide does not fit an atlas {width} wide")
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        positions[i] = (x, y)
        x += w
        shelf = max(shelf, h)
    return positions, y + shelf


def _aligned_basis(track: PlaneTrack) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``plane_basis`` of the track's plane turned in the plane so that ``e1`` runs along the longest side of the
    mesh's minimum-area bounding rectangle: the chart's rectangle then wastes least of the atlas (a diagonal strip
    in an axis-aligned box wastes most of it)."""
    import shapely

    origin, e1, e2 = plane_basis(track.normal, track.offset)
    rel = np.asarray(track.vertices, dtype=np.float64) - origin
    P = np.column_stack([rel @ e1, rel @ e2])
    box = shapely.minimum_rotated_rectangle(shapely.MultiPoint(P))
    if box.geom_type != "Polygon":  # degenerate (a line or a point): keep the basis
        return origin, e1, e2
    corners = np.asarray(box.exterior.coords)[:3]
    edges = np.diff(corners, axis=0)
    d = edges[int(np.argmax(np.linalg.norm(edges, axis=1)))]
    c, s = d / max(np.linalg.norm(d), 1e-12)
    return origin, c * e1 + s * e2, -s * e1 + c * e2


def _charts(tracks: Sequence[PlaneTrack], world_from_cam: np.ndarray, K: np.ndarray) -> list[_Chart]:
    focal = float(np.sqrt(K[0, 0] * K[1, 1]))
    charts = []
    for idx, t in enumerate(tracks):
        if len(t.faces) == 0 or not t.observations:
            continue
        basis = _aligned_basis(t)
        origin, e1, e2 = basis
        P = np.column_stack([(t.vertices - origin) @ e1, (t.vertices - origin) @ e2])
        lo, hi = P.min(0), P.max(0)
        centre = origin + (lo + hi) @ np.stack([e1, e2]) / 2
        dist = [np.linalg.norm(centre - world_from_cam[f][:3, 3]) for f, _ in t.observations]
        charts.append(_Chart(index=idx, basis=basis, lo=lo, size_m=hi - lo, native=focal / max(min(dist), 1e-6)))
    return charts


def _layout(charts: list[_Chart], options: TextureOptions) -> tuple[tuple[int, int], float]:
    """Densities, shapes and atlas positions of the charts; returns ``((width, height), scale)`` of the atlas."""
    pad, cap = options.padding, options.max_size
    side_cap = min(options.max_plane_px, cap) - 2 * pad
    if side_cap < 1:
        raise ValueError(f"texture padding {pad} leaves no room in a {cap} px atlas")
    base = [min(options.max_px_per_m, options.oversample * c.native) for c in charts]

    def shapes(scale):
        out = []
        for c, b in zip(charts, base):
            density = b * scale
            longest = float(max(c.size_m.max(), 1e-9))
            density = min(density, side_cap / longest)
            # (at most side_cap: the product can round a hair above it)
            w, h = (min(side_cap, max(1, math.ceil(s * density - 1e-9))) for s in c.size_m)
            out.append((density, (w + 2 * pad, h + 2 * pad)))
        return out

    area = sum(w * h for _, (w, h) in shapes(1.0))
    scale = min(1.0, math.sqrt(0.9 * cap * cap / max(area, 1)))
    for _ in range(200):
        layout = shapes(scale)
        sizes = [s for _, s in layout]
        total = sum(w * h for w, h in sizes)
        width = min(cap, max(max(w for w, _ in sizes), math.ceil(math.sqrt(total * 1.15))))
        width = min(cap, -(-width // 4) * 4)
        positions, height = shelf_pack(sizes, width)
        if height <= cap:
            break
        scale *= 0.93
    else:  # pragma: no cover - every chart shrinks to 1 texel plus padding long before
        raise ValueError("the plane textures do not fit the atlas")
    for c, (density, (w, h)), at in zip(charts, layout, positions):
        c.density, c.shape, c.at = density, (h, w), at
    return (width, -(-height // 4) * 4), scale


def _mesh_mask(track: PlaneTrack, chart: _Chart, pad: int) -> np.ndarray:
    """``[h, w]`` bool: texels whose centre lies on the track's mesh."""
    from PIL import Image, ImageDraw

    h, w = chart.shape
    xy = _texel_xy(track.vertices, chart, pad)
    img = Image.new("L", (w, h), 0)
    draw = ImageDraw.Draw(img)
    for f in np.asarray(track.faces, dtype=np.int64):
        # PIL's polygon coordinates put pixel centres at integers
        draw.polygon([tuple(p) for p in xy[f] - 0.5], fill=1, outline=1)
    return np.asarray(img, dtype=bool)


def _texel_xy(points: np.ndarray, chart: _Chart, pad: int) -> np.ndarray:
    """``[N, 2]`` texel coordinates (x right, y down, texel centres at +0.5) of world points on the chart's plane."""
    origin, e1, e2 = chart.basis
    rel = np.asarray(points, dtype=np.float64) - origin
    return (np.column_stack([rel @ e1, rel @ e2]) - chart.lo) * chart.density + pad


def _cam_from_texel(chart: _Chart, cam_from_world: np.ndarray, pad: int) -> np.ndarray:
    """``[3, 3]`` map of homogeneous texel coordinates ``(a, b, 1)`` (integer a, b: the texel's column and row) to
    the camera-frame point of the texel's centre."""
    origin, e1, e2 = chart.basis
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    plane_from_texel = np.array([[1 / chart.density, 0, chart.lo[0] + (0.5 - pad) / chart.density],
                                 [0, 1 / chart.density, chart.lo[1] + (0.5 - pad) / chart.density],
                                 [0, 0, 1]])
    return np.column_stack([R @ e1, R @ e2, R @ origin + t]) @ plane_from_texel


class _Visibility:
    """How much a frame counts at each texel: its segmentation has the observation's plane there (``labels``), no
    mesh of the scene lies in front of it (``depth``: open3d ray casting of the meshes), both (``both``: the z-test
    decides, and a frame whose segment there is another plane counts ``LABEL_MISS`` as much), or every frame fully
    (``none``); on maps at ``scale`` of the images."""

    def __init__(self, mode: str, tracks: Sequence[PlaneTrack], summaries: Sequence[FrameSummary] | None,
                 K: np.ndarray, width: int, height: int, scale: float):
        self.mode = "depth" if mode in ("labels", "both") and not summaries else mode
        self.summaries = summaries
        self.w, self.h = max(1, round(width * scale)), max(1, round(height * scale))
        self.sx, self.sy = self.w / width, self.h / height
        if self.mode in ("depth", "both"):
            import open3d as o3d

            self.o3d = o3d
            self.scene = o3d.t.geometry.RaycastingScene()
            for t in tracks:
                if len(t.faces):
                    self.scene.add_triangles(o3d.core.Tensor(np.asarray(t.vertices, np.float32)),
                                             o3d.core.Tensor(np.asarray(t.faces, np.uint32)))
            self.K = geometry.scale_intrinsics(K, self.sx, self.sy)

    def frame(self, i: int, cam_from_world: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Frame ``i``'s maps: ``([h, w]`` plane index or None, ``[h, w]`` z-depth of the meshes (inf where none) or
        None), as the mode needs them."""
        labels = depth = None
        if self.mode in ("labels", "both"):
            labels = self.summaries[i].rasterize((self.w, self.h))
        if self.mode in ("depth", "both"):
            rays = self.o3d.t.geometry.RaycastingScene.create_rays_pinhole(
                self.o3d.core.Tensor(self.K), self.o3d.core.Tensor(cam_from_world), self.w, self.h)
            depth = self.scene.cast_rays(rays)["t_hit"].numpy()  # z-depth: the rays have unit z
        return labels, depth

    def factor(self, maps, k: int, uv: np.ndarray, z: np.ndarray) -> np.ndarray | None:
        """``[T]`` weight factor in [0, 1] of texels at pixels ``uv [2, T]`` and depth ``z`` of observation ``k``
        (None: 1 everywhere)."""
        labels, depth = maps
        if labels is None and depth is None:
            return None
        # nan and infinite positions (texels at the camera's depth 0) to the first pixel; their weight is 0
        u = np.clip(np.nan_to_num(uv[0] * self.sx, nan=0, posinf=0, neginf=0), 0, self.w - 1).astype(np.int64)
        v = np.clip(np.nan_to_num(uv[1] * self.sy, nan=0, posinf=0, neginf=0), 0, self.h - 1).astype(np.int64)
        out = np.ones(len(z), np.float32)
        if depth is not None:  # 5% + 1 cm: a slanted plane's depth varies within a map pixel
            out[z > depth[v, u] * 1.05 + 0.01] = 0
        if labels is not None:
            out[labels[v, u] != k] *= 0 if depth is None else LABEL_MISS
        return out


TILE = 16  # texels a side of the tiles that are tested against a frame's view as a whole
_OUTSIDE_PX = 1.0  # a tile counts as out of view only this far beyond the image (float32 rounding inside a tile)


def _tiles(rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(tile [T], corners [2, 4 * tiles])``: the TILE x TILE tile of each texel (``rows``, ``cols``: integer
    positions) and, per tile, the (col, row) corners of its square (which holds its texels)."""
    per_row = int(cols.max()) // TILE + 1  # tiles in a row of the chart
    keys, tile = np.unique((rows // TILE) * per_row + cols // TILE, return_inverse=True)
    r0, c0 = (keys // per_row) * TILE, (keys % per_row) * TILE
    r1, c1 = r0 + TILE - 1, c0 + TILE - 1
    corners = np.stack([np.concatenate([c0, c1, c0, c1]), np.concatenate([r0, r0, r1, r1])])
    return tile.reshape(-1), corners.astype(np.float32)


def _tiles_in_view(G: np.ndarray, K: np.ndarray, width: int, height: int, corners: np.ndarray) -> np.ndarray:
    """``[tiles]`` bool: False where no texel of the tile can have a weight in this frame, since its square (a
    convex patch of the plane) lies behind the camera or, wholly in front, projects beyond one side of the image
    (:func:`view_weights` is 0 there); True where it may be in view."""
    X = G[:, :2] @ corners + G[:, 2:]  # [3, 4 * tiles] camera-frame corners
    n = corners.shape[1] // 4
    z = X[2].reshape(4, n)
    front = (z > 1e-3).all(0)
    behind = (z < -1e-3).all(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = ((K[:2].astype(np.float32) @ X) / X[2]).reshape(2, 4, n)
    out = front & ((u < -_OUTSIDE_PX).all(0) | (u > width + _OUTSIDE_PX).all(0) | (v < -_OUTSIDE_PX).all(0)
                   | (v > height + _OUTSIDE_PX).all(0))
    return ~(behind | out)


def _pack(weights: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """``[M]`` uint64 samples: a float32 weight (>= 0) in the high 32 bits, its ``rgb [M, 3]`` uint8 colour in the
    low 24. The bits of non-negative float32 values sort as the values do, so the items sort by weight."""
    rgb = np.asarray(rgb, np.uint8).astype(np.uint32)
    colour = rgb[:, 0] | (rgb[:, 1] << 8) | (rgb[:, 2] << 16)
    return (np.asarray(weights, np.float32).view(np.uint32).astype(np.uint64) << np.uint64(32)) | colour


def _weights(samples: np.ndarray) -> np.ndarray:
    """The float32 weights of :func:`_pack` ed samples (any shape)."""
    return (samples >> np.uint64(32)).astype(np.uint32).view(np.float32)


def _colours(samples: np.ndarray) -> np.ndarray:
    """``[..., 3]`` uint8 colours of :func:`_pack` ed samples."""
    return (samples & np.uint64(0xFFFFFF)).astype(np.uint32)[..., None].view(np.uint8)[..., :3]


def _insert(chart: _Chart, cells: np.ndarray, samples: np.ndarray) -> None:
    """Put new :func:`_pack` ed samples (``[M]`` at the chart's texels ``cells [M]``, each weighing more than that
    texel's last kept one) among the chart's best ``views + 1`` per texel, kept sorted descending by weight."""
    kept = chart.samples[cells]  # texel-major: one gather of contiguous rows
    weights = samples >> np.uint64(32)
    pos = ((kept >> np.uint64(32)) > weights[:, None]).sum(1)[:, None]  # where it goes; the last entry falls off
    slot = np.arange(kept.shape[1])
    up = np.concatenate([kept[:, :1], kept[:, :-1]], 1)  # each entry's upper neighbour (the first: never used)
    chart.samples[cells] = np.where(pos < slot, up, np.where(pos == slot, samples[:, None], kept))


def _sample_rgb(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``[N, 3]`` bilinear samples of ``image [H, W, 3]`` float32 at pixels ``xy [N, 2]`` (centres at +0.5; every
    ``xy`` at least half a pixel inside the image)."""
    h, w = image.shape[:2]
    x = np.clip(xy[:, 0] - 0.5, 0, w - 1.001)
    y = np.clip(xy[:, 1] - 0.5, 0, h - 1.001)
    x0, y0 = x.astype(np.int64), y.astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    # each pixel's three channels as one 12-byte item: one gather per corner instead of a row gather (4x faster)
    pixels = np.ascontiguousarray(image, dtype=np.float32).reshape(-1, 3).view("V12").reshape(-1)
    i = y0 * w + x0
    a, b, c, d = (np.take(pixels, j).view(np.float32).reshape(-1, 3) for j in (i, i + 1, i + w, i + w + 1))
    top = a + (b - a) * fx
    bottom = c + (d - c) * fx
    return top + (bottom - top) * fy


def _fill(chart: _Chart, track: PlaneTrack) -> tuple[np.ndarray, int, int]:
    """``(rgb [h, w, 3] uint8, texels on the mesh, of them seen)`` of a filled chart."""
    h, w = chart.shape
    rgb, seen = blend(_weights(chart.samples).T, _colours(chart.samples).transpose(1, 0, 2))
    image = np.zeros((h * w, 3), np.float32)
    known = np.zeros(h * w, bool)
    image[chart.cells[seen]] = rgb[seen]
    known[chart.cells[seen]] = True
    image, known = image.reshape(h, w, 3), known.reshape(h, w)
    if known.any():
        if not known.all():
            _, (rows, cols) = ndimage.distance_transform_edt(~known, return_indices=True)
            image = image[rows, cols]
    else:
        image[:] = np.asarray(track.color, np.float32)
    inside = chart.inside
    return np.clip(np.round(image), 0, 255).astype(np.uint8), int(inside.sum()), int((inside & known).sum())


@dataclass(frozen=True)
class _Frame:
    """One frame as the charts are sampled from it."""

    index: int
    image: np.ndarray  # [H, W, 3] uint8
    cam_from_world: np.ndarray  # [4, 4]
    sharp: float  # sharpness_factor of the frame


def _sample_frame(frame: _Frame, frame_map, charts: Sequence[_Chart], tracks: Sequence[PlaneTrack], K: np.ndarray,
                  width: int, height: int, factor) -> None:
    """Sample ``frame`` into those of ``charts`` whose tracks it observes, keeping each texel's best samples
    (``frame_map`` and ``factor``: :class:`_Visibility`'s maps of the frame and its weight factor)."""
    image_f = None
    feather = 0.05 * min(width, height)
    K32 = K[:2].astype(np.float32)
    for c, obs_k in ((chart, k) for chart in charts for k in chart.frames.get(frame.index, ())):
        t = tracks[c.index]
        n_c, d_c = geometry.transform_plane(frame.cam_from_world, t.normal, t.offset)
        if d_c <= 0:  # the camera sees the plane's back
            continue
        G = _cam_from_texel(c, frame.cam_from_world, c.pad).astype(np.float32)
        # the texels of the tiles that may be in view (the others' weight is 0: the same samples, less work)
        near = _tiles_in_view(G, K, width, height, c.tile_corners)
        if not near.any():
            continue
        at = np.flatnonzero(near[c.tile]) if not near.all() else np.arange(len(c.cells))
        X = G[:, :1] * c.cols[at] + G[:, 1:2] * c.rows[at] + G[:, 2:]  # [3, T] camera-frame texel centres
        z = X[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (K32 @ X) / z
        weight = view_weights(X, d_c, uv, width, height, feather) * frame.sharp
        f = factor(frame_map, obs_k, uv, z)
        if f is not None:
            weight *= f
        keep = np.flatnonzero(weight > _weights(c.samples[at, -1]))  # > 0: inside the image, in front, seen
        live, weight, uv = at[keep], weight[keep], uv[:, keep]
        if len(live):
            if image_f is None:
                image_f = np.asarray(frame.image, dtype=np.float32)
            rgb = _sample_rgb(image_f, uv.T)
            _insert(c, live, _pack(weight, np.clip(np.round(rgb), 0, 255).astype(np.uint8)))


def _fill_all(charts: Sequence[_Chart], tracks: Sequence[PlaneTrack]) -> dict:
    """``{chart index: _fill(...)}`` of the whole ``charts``, each chart's samples freed once it is filled, and
    ``{(chart index, first cell): samples}`` of the parts of split charts (filled once put together)."""
    out = {}
    for c in charts:
        if c.part is None:
            out[c.index] = _fill(c, tracks[c.index])
        else:
            out[(c.index, int(c.part[0]))] = c.samples
        c.samples = c.rows = c.cols = c.tile = c.tile_corners = None
    return out


def _split(c: _Chart, parts: int) -> list[_Chart]:
    """``c`` as ``parts`` charts of about equal numbers of texels, whole tiles each (a texel's samples depend on that
    texel alone; :func:`_join` puts the parts' samples back)."""
    cumulative = np.cumsum(np.bincount(c.tile))
    cuts = [0, *np.searchsorted(cumulative, len(c.cells) * np.arange(1, parts) / parts, side="right").tolist(),
            len(cumulative)]
    corners = c.tile_corners.reshape(2, 4, -1)
    out = []
    for t0, t1 in zip(cuts[:-1], cuts[1:]):
        sel = np.flatnonzero((c.tile >= t0) & (c.tile < t1))
        if len(sel):
            out.append(replace(c, cells=c.cells[sel], rows=c.rows[sel], cols=c.cols[sel], samples=c.samples[sel],
                               tile=c.tile[sel] - t0, tile_corners=corners[:, :, t0:t1].reshape(2, -1), part=sel))
    return out


def _join(charts: Sequence[_Chart], groups: Sequence[Sequence[_Chart]], filled: dict) -> None:
    """The samples of the split charts' parts (``filled[(index, first cell)]``) put back in their ``charts``."""
    by_index = {c.index: c for c in charts}
    for part in (p for group in groups for p in group if p.part is not None):
        by_index[part.index].samples[part.part] = filled.pop((part.index, int(part.part[0])))


def _groups(charts: list[_Chart], workers: int) -> list[list[_Chart]]:
    """The charts in ``workers`` groups of about equal work (texels times observing frames), a chart with more than
    a group's share split into parts (:func:`_split`); one group where jobs cannot fork (parallel.can_fork)."""
    workers = workers if parallel.can_fork() else 1
    if workers <= 1:
        return [list(charts)]
    load = lambda c: len(c.cells) * len(c.frames)  # noqa: E731
    share = sum(load(c) for c in charts) / workers
    pieces = [p for c in charts for p in (_split(c, math.ceil(load(c) / share)) if load(c) > share else [c])]
    groups: list[list[_Chart]] = [[] for _ in range(workers)]
    totals = [0] * workers
    for c in sorted(pieces, key=lambda c: -load(c)):
        j = int(np.argmin(totals))
        groups[j].append(c)
        totals[j] += load(c)
    return [g for g in groups if g] or [[]]


class _Helper:
    """A forked process that fills one group of charts from the frames this process sends it (images, poses and
    visibility maps: the ray casting and the label maps stay here), and sends back each chart's filled texture."""

    def __init__(self, charts: list[_Chart], tracks: Sequence[PlaneTrack], K: np.ndarray, width: int, height: int,
                 factor):
        import multiprocessing

        context = multiprocessing.get_context("fork")
        self.conn, child = context.Pipe()
        self.frames = set().union(*(c.frames for c in charts))
        self.received = False  # the process has sent its result (or its error)
        self.process = context.Process(target=_helper_main, args=(child, charts, tracks, K, width, height, factor),
                                       daemon=True)
        self.process.start()
        child.close()

    def send(self, frame: _Frame, frame_map) -> None:
        if frame.index in self.frames:
            try:
                self.conn.send((frame, frame_map))
            except OSError:  # the process has ended: with the error it sent, where it did
                self._failed()

    def result(self) -> dict:
        try:
            self.conn.send(None)
        except OSError:
            self._failed()
        return self._receive()

    def _receive(self) -> dict:
        try:
            out = self.conn.recv()
        except (EOFError, OSError):
            raise RuntimeError("a texture worker process ended without its result (out of memory?)") from None
        self.received = True
        if isinstance(out, BaseException):
            raise out
        return out

    def _failed(self) -> None:
        self._receive()
        raise RuntimeError("a texture worker process ended early")

    def close(self) -> None:
        """Stop the process: it has ended after sending its result, else (an error or an interrupt here) it is
        terminated (the other processes forked since hold this pipe too, so it would not see the pipe close)."""
        self.conn.close()
        if self.received:
            self.process.join(5)
        if self.process.is_alive():
            self.process.terminate()
        self.process.join()


def _helper_main(conn, charts, tracks, K, width, height, factor) -> None:
    """A :class:`_Helper` 's process: sample every frame it is sent, then send the filled charts (or the error)."""
    parallel.ignore_interrupts()
    try:
        while (item := conn.recv()) is not None:
            frame, frame_map = item
            _sample_frame(frame, frame_map, charts, tracks, K, width, height, factor)
        conn.send(_fill_all(charts, tracks))
    except BaseException as error:  # noqa: BLE001 - sent to the parent, which raises it
        conn.send(error)
    finally:
        conn.close()


def texture_planes(
    tracks: Sequence[PlaneTrack], world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int, images,
    options: TextureOptions | None = None, *, summaries: Sequence[FrameSummary] | None = None,
    progress: Progress | None = None,
) -> tuple[list[PlaneTrack], TextureAtlas | None, TextureReport]:
    """Texture every track with a mesh from the frames that observe it.

    Args:
        tracks: the scene's plane tracks (world frame; ``observations`` name the frames that see each).
        world_from_cam: ``[n, 4, 4]`` poses of the frames; ``K`` ``[3, 3]`` their intrinsics at ``width x height``.
        images: ``images[i]`` is frame ``i`` as ``[height, width, 3]`` uint8 (``Frames.images``: decoded lazily).
        options: :class:`TextureOptions`.
        summaries: the frame summaries the tracks were made from (``Scene.frame_summaries``; their segments decide
            which texels a frame sees), or None (a z-test against the meshes decides).

    Returns:
        ``(tracks, atlas, report)``: the tracks with ``uv`` (``[V, 2]`` texture coordinates of each vertex in the
        atlas, (0, 0) its top-left corner, (1, 1) its bottom-right), the :class:`~seqplanes.types.TextureAtlas`
        (None when no track has a mesh) and a :class:`TextureReport`.
    """
    options = options or TextureOptions()
    progress = progress or no_progress
    start = time.perf_counter()
    world_from_cam = np.asarray(world_from_cam, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    tracks = list(tracks)
    charts = _charts(tracks, world_from_cam, K)
    if not charts:
        return tracks, None, TextureReport(0, (0, 0), 0, 0.0, options.visibility, 0.0, 0.0, 1.0, 0,
                                           time.perf_counter() - start)
    (atlas_w, atlas_h), scale = _layout(charts, options)
    pad, k = options.padding, options.views
    for c in charts:
        c.inside = _mesh_mask(tracks[c.index], c, pad)
        region = ndimage.binary_dilation(c.inside, iterations=pad + 1)
        c.cells = np.flatnonzero(region).astype(np.int64)
        rows, cols = np.divmod(c.cells, c.shape[1])
        c.rows, c.cols = rows.astype(np.float32), cols.astype(np.float32)
        c.samples = np.zeros((len(c.cells), k + 1), np.uint64)
        c.tile, c.tile_corners = _tiles(rows, cols)
        c.pad = pad
        for f, obs_k in tracks[c.index].observations:
            c.frames.setdefault(int(f), []).append(int(obs_k))
    observing = sorted(set().union(*(c.frames for c in charts)))
    if summaries is not None and len(summaries) != len(world_from_cam):
        raise ValueError(f"{len(summaries)} frame summaries for {len(world_from_cam)} frames")
    seer = _Visibility(options.visibility, tracks, summaries, K, width, height, options.visibility_scale)
    groups = _groups(charts, options.workers or min(parallel.cpu_cores(), 4))
    # each group in a forked process where there are several (this one reads the frames and makes the maps)
    helpers = [_Helper(group, tracks, K, width, height, seer.factor) for group in groups] if len(groups) > 1 else []
    try:
        recent: list[float] = []
        for i in progress(observing, desc="texture", total=len(observing)):
            image = np.asarray(images[i])
            value = sharpness(image)
            recent = (recent + [value])[-SHARPNESS_WINDOW:]
            frame = _Frame(i, image, geometry.invert(world_from_cam[i]), sharpness_factor(value, recent))
            frame_map = seer.frame(i, frame.cam_from_world)
            for helper in helpers:
                helper.send(frame, frame_map)
            if not helpers:
                _sample_frame(frame, frame_map, groups[0], tracks, K, width, height, seer.factor)
        filled = _fill_all(groups[0], tracks) if not helpers else {}
        for helper in helpers:
            filled |= helper.result()
        _join(charts, groups, filled)
        for c in charts:  # the charts split between the workers
            if c.index not in filled:
                filled[c.index] = _fill(c, tracks[c.index])
    finally:
        for helper in helpers:
            helper.close()

    atlas = np.zeros((atlas_h, atlas_w, 3), np.uint8)
    rects, out = {}, list(tracks)
    texels = seen = 0
    for c in charts:
        t = tracks[c.index]
        rgb, inside, seen_c = filled[c.index]
        texels, seen = texels + inside, seen + seen_c
        h, w = c.shape
        x, y = c.at
        atlas[y:y + h, x:x + w] = rgb
        rects[int(t.track_id)] = (int(x), int(y), int(w), int(h))
        xy = _texel_xy(t.vertices, c, pad) + np.array([x, y])
        out[c.index] = replace(t, uv=(xy / np.array([atlas_w, atlas_h])).astype(np.float64))
    report = TextureReport(
        planes=len(charts), atlas=(atlas_w, atlas_h), texels=texels, seen=seen / max(texels, 1), visibility=seer.mode,
        px_per_m_median=float(np.median([c.density for c in charts])), fill=texels / (atlas_w * atlas_h),
        scale=float(scale), frames=len(observing),
        seconds=time.perf_counter() - start)
    return out, TextureAtlas(image=atlas, rects=rects), report
