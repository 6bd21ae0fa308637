"""Material families as texture maps: procedural ones (paint, wood, tiles, bricks, carpet, wallpaper, concrete) and
photographic ones (a catalogue image tiled at its real-world size, see ``synth/assets.py``).

A texture is computed once per surface on a grid in that surface's own 2D coordinates (metres), so a surface
looks the same from every view; a small mip pyramid keeps distant patterns from aliasing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FAMILIES = ("paint", "wood", "tiles", "bricks", "carpet", "wallpaper", "concrete")  # the procedural ones
PHOTO = "photo"  # a photographic texture (``photo_material``)

# Which families suit which kind of surface, with weights (walls are mostly near-textureless paint, as in real rooms).
_FAMILIES_FOR = {
    "wall": {"paint": 0.55, "wallpaper": 0.2, "bricks": 0.1, "tiles": 0.07, "concrete": 0.08},
    "floor": {"wood": 0.4, "tiles": 0.25, "carpet": 0.25, "concrete": 0.1},
    "ceiling": {"paint": 0.85, "concrete": 0.1, "tiles": 0.05},
    "furniture": {"wood": 0.45, "paint": 0.3, "concrete": 0.05, "carpet": 0.1, "wallpaper": 0.1},
    "fabric": {"carpet": 0.5, "wallpaper": 0.3, "paint": 0.2},
    "door": {"wood": 0.6, "paint": 0.4},
    "picture": {"wallpaper": 0.35, "carpet": 0.25, "tiles": 0.2, "concrete": 0.2},
    "board": {"paint": 0.7, "carpet": 0.3},
    "window": {"paint": 1.0},
    "object": {"paint": 0.4, "concrete": 0.2, "wood": 0.2, "carpet": 0.2},
}


@dataclass(frozen=True)
class Material:
    """A procedural material: family, linear albedo colours ``[k, 3]`` in (0, 1), a pattern scale in metres."""

    family: str
    colors: np.ndarray  # [k, 3] linear albedo, k >= 3 (base, secondary, line/grout colour)
    scale: float  # tile size, plank width, stripe width or noise cell size (metres)
    strength: float  # contrast of the pattern's variation (0 = flat)
    seed: int  # seed of the texture content (lattice noise, per-tile jitter)
    image: tuple[np.ndarray, ...] | None = None  # photo: mip pyramid of the linear image, level l [h/2^l, w/2^l, 3]
    image_size: tuple[float, float] = (0.0, 0.0)  # photo: metres of surface one image covers (width, height)


@dataclass(frozen=True)
class Texture:
    """Mip pyramid of an albedo map over ``[u0, u0 + nu * texel] x [v0, v0 + nv * texel]`` (level l: texel 2^l)."""

    levels: tuple[np.ndarray, ...]  # level l: [nv / 2^l, nu / 2^l, 3] float32
    u0: float
    v0: float
    texel: float


def image_pyramid(image: np.ndarray, min_size: int = 4) -> tuple[np.ndarray, ...]:
    """Box-filtered mip levels of an ``[h, w, 3]`` image (level 0 = the image), down to ``min_size`` pixels."""
    level = np.ascontiguousarray(image, np.float32)
    levels = [level]
    while min(level.shape[:2]) >= 2 * min_size:
        h, w = (level.shape[0] // 2) * 2, (level.shape[1] // 2) * 2
        level = np.ascontiguousarray(level[:h, :w].reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3)))
        levels.append(level)
    return tuple(levels)


def photo_material(levels: tuple[np.ndarray, ...], size: tuple[float, float], tint: np.ndarray,
                   seed: int = 0) -> Material:
    """A photographic material: ``levels`` (:func:`image_pyramid` of a linear image) tiled every ``size`` metres
    (width along u, height along v), times ``tint [3]`` (colour and brightness variation)."""
    tint = np.asarray(tint, np.float64).reshape(3)
    if size[0] <= 0 or size[1] <= 0:
        raise ValueError(f"a photo material needs a positive size in metres, got {size}")
    return Material(family=PHOTO, colors=np.stack([tint, tint, tint]), scale=float(size[0]), strength=0.0,
                    seed=int(seed), image=tuple(levels), image_size=(float(size[0]), float(size[1])))


def _photo_albedo(material: Material, u: np.ndarray, v: np.ndarray, texel: float) -> np.ndarray:
    """A photo material on a texel grid: the mip level whose pixels are just finer than a texel, bilinear with
    wrap-around; image rows run down the surface (v up on walls), so the photo is upright."""
    levels = material.image
    w_m, h_m = material.image_size
    px = w_m / levels[0].shape[1]  # metres per pixel at level 0
    lvl = int(np.clip(np.floor(np.log2(max(texel / px, 1.0))), 0, len(levels) - 1))
    img = levels[lvl]
    h, w = img.shape[:2]
    x = (u / w_m) * w - 0.5
    y = (-v / h_m) * h - 0.5
    i0 = np.floor(x).astype(np.int64)
    j0 = np.floor(y).astype(np.int64)
    fx = (x - i0).astype(np.float32)[None, :, None]
    fy = (y - j0).astype(np.float32)[:, None, None]
    i0, i1 = i0 % w, (i0 + 1) % w
    j0, j1 = j0 % h, (j0 + 1) % h
    r0, r1 = img[j0], img[j1]
    top = r0[:, i0] * (1 - fx) + r0[:, i1] * fx
    bot = r1[:, i0] * (1 - fx) + r1[:, i1] * fx
    out = top * (1 - fy) + bot * fy
    return out * material.colors[0].astype(np.float32)[None, None, :]


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def _color(rng: np.random.Generator, hue=None, sat=(0.0, 0.4), val=(0.4, 0.9)) -> np.ndarray:
    h = rng.random() if hue is None else (hue + rng.normal(0, 0.03)) % 1.0
    rgb = _hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val))
    return np.clip(rgb, 0.02, 0.95) ** 2.2  # sRGB-ish choice -> linear albedo


def sample_material(rng: np.random.Generator, kind: str) -> Material:
    """A random material suited to a surface ``kind`` (a key of the family table: wall, floor, furniture, ...)."""
    table = _FAMILIES_FOR.get(kind, _FAMILIES_FOR["object"])
    names = list(table)
    w = np.array([table[n] for n in names])
    family = names[int(rng.choice(len(names), p=w / w.sum()))]
    seed = int(rng.integers(0, 2**31 - 1))
    if family == "paint":
        if kind == "window":  # daylight through glass: pale blue to white
            base = _color(rng, hue=rng.uniform(0.52, 0.62), sat=(0.02, 0.3), val=(0.85, 1.0))
        elif kind in ("wall", "ceiling", "board"):
            # most real walls are white, off-white or greige; a few carry a light tint
            sat = (0.0, 0.08) if rng.random() < 0.7 else (0.08, 0.3)
            base = _color(rng, hue=rng.uniform(0.05, 0.15) if rng.random() < 0.6 else None, sat=sat,
                          val=(0.65, 0.95))
        else:
            base = _color(rng, sat=(0.0, 0.55), val=(0.2, 0.9))
        strength = rng.uniform(0.01, 0.06)
        scale = rng.uniform(0.4, 1.5)
        colors = np.stack([base, base * 0.92, base * 0.85])
    elif family == "wood":
        hue = rng.uniform(0.05, 0.11)
        light = _color(rng, hue=hue, sat=(0.3, 0.6), val=(0.35, 0.8))
        dark = light * rng.uniform(0.45, 0.75)
        colors = np.stack([light, dark, dark * 0.5])
        scale = rng.uniform(0.08, 0.25) if kind == "floor" else rng.uniform(0.4, 1.0)  # plank width
        strength = rng.uniform(0.4, 1.0)
    elif family == "tiles":
        base = _color(rng, sat=(0.0, 0.35), val=(0.5, 0.95))
        grout = _color(rng, sat=(0.0, 0.1), val=(0.3, 0.9))
        colors = np.stack([base, base * rng.uniform(0.8, 1.0), grout])
        scale = rng.uniform(0.1, 0.6)
        strength = rng.uniform(0.02, 0.12)
    elif family == "bricks":
        base = _color(rng, hue=rng.uniform(0.0, 0.08), sat=(0.3, 0.7), val=(0.35, 0.8))
        if rng.random() < 0.3:  # painted brick
            base = _color(rng, sat=(0.0, 0.2), val=(0.7, 0.95))
        mortar = _color(rng, sat=(0.0, 0.1), val=(0.55, 0.9))
        colors = np.stack([base, base * 0.75, mortar])
        scale = rng.uniform(0.2, 0.3)  # brick length
        strength = rng.uniform(0.08, 0.25)
    elif family == "carpet":
        base = _color(rng, sat=(0.0, 0.45), val=(0.2, 0.8))
        other = _color(rng, sat=(0.0, 0.45), val=(0.2, 0.8)) if rng.random() < 0.4 else base * 0.7
        colors = np.stack([base, other, base * 1.2])
        scale = rng.uniform(0.2, 0.8)
        strength = rng.uniform(0.1, 0.35)
    elif family == "wallpaper":
        a = _color(rng, sat=(0.0, 0.3), val=(0.55, 0.95))
        b = _color(rng, hue=rng.random(), sat=(0.0, 0.45), val=(0.3, 0.9))
        c = (a + b) / 2
        colors = np.stack([a, b, c])
        scale = rng.uniform(0.02, 0.15)  # stripe width or motif size
        strength = rng.uniform(0.3, 1.0)
    elif family == "concrete":
        base = _color(rng, sat=(0.0, 0.12), val=(0.45, 0.85))
        colors = np.stack([base, base * 0.8, base * 0.6])
        scale = rng.uniform(0.1, 0.5)
        strength = rng.uniform(0.08, 0.25)
    else:  # pragma: no cover - FAMILIES and the table are kept in step
        raise ValueError(f"unknown material family {family!r}")
    return Material(family=family, colors=np.clip(colors, 0.005, 0.95), scale=float(scale),
                    strength=float(strength), seed=seed)


# --------------------------------------------------------------------------------------------------
# building blocks on a texel grid: u [nu], v [nv] texel-centre coordinates in metres
# --------------------------------------------------------------------------------------------------


_H1, _H2 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F)
_H3, _H4 = np.uint64(0xFF51AFD7ED558CCD), np.uint64(0xC4CEB9FE1A85EC53)


def _hash01(i: np.ndarray, j: np.ndarray, key: int) -> np.ndarray:
    """Uniform [0, 1) float32 per integer lattice point (i, j) (broadcast), an exact integer hash (the same on
    every CPU), so patterns are anchored to the plane's coordinates and not to a texture's extent."""
    h = (np.asarray(i, np.int64).astype(np.uint64) * _H1) ^ (np.asarray(j, np.int64).astype(np.uint64) * _H2)
    h ^= np.uint64(key & 0xFFFFFFFFFFFF)
    h ^= h >> np.uint64(33)
    h *= _H3
    h ^= h >> np.uint64(33)
    h *= _H4
    h ^= h >> np.uint64(33)
    return (h >> np.uint64(40)).astype(np.float32) * np.float32(2.0**-24)


def _value_noise(key: int, u: np.ndarray, v: np.ndarray, cell: float) -> np.ndarray:
    """Smooth lattice noise ``[nv, nu]`` in [0, 1], lattice spacing ``cell`` anchored at u = v = 0 (separable
    bilinear with smoothstep weights; ``u``, ``v`` increasing)."""
    x = u / cell
    y = v / cell
    fx0, fy0 = np.floor(x), np.floor(y)
    i0, j0 = int(fx0[0]), int(fy0[0])
    cols = np.arange(i0, int(fx0[-1]) + 2)
    rows = np.arange(j0, int(fy0[-1]) + 2)
    lat = _hash01(cols[None, :], rows[:, None], key)  # [gv, gu]
    i = fx0.astype(np.int64) - i0
    fx = (x - fx0).astype(np.float32)
    fx = fx * fx * (3 - 2 * fx)
    r = lat[:, i] * (1 - fx) + lat[:, i + 1] * fx  # [gv, nu]
    j = fy0.astype(np.int64) - j0
    fy = (y - fy0).astype(np.float32)[:, None]
    fy = fy * fy * (3 - 2 * fy)
    return r[j] * (1 - fy) + r[j + 1] * fy


def _fbm(key: int, u: np.ndarray, v: np.ndarray, cell: float, octaves: int, texel: float):
    """Sum of noise octaves ``[nv, nu]`` (cells ``cell / 2^k`` down to two texels), normalised to [0, 1]."""
    out = np.zeros((len(v), len(u)), np.float32)
    total = 0.0
    amp = 1.0
    for k in range(octaves):
        if cell < 2 * texel:
            break
        out += amp * _value_noise(key * 31 + k, u, v, cell)
        total += amp
        cell /= 2.0
        amp *= 0.5
    if total == 0.0:
        return np.full((len(v), len(u)), 0.5, np.float32)
    return out / total


def _speckle(key: int, u: np.ndarray, v: np.ndarray, texel: float) -> np.ndarray:
    """Per-texel white noise ``[nv, nu]`` in [0, 1), anchored to the texel lattice."""
    return _hash01(np.floor(u / texel)[None, :], np.floor(v / texel)[:, None], key)


def _line_mask(coord: np.ndarray, period: float, width: float, texel: float) -> np.ndarray:
    """Coverage in [0, 1] of lines of ``width`` every ``period`` (along one axis), box-filtered over a texel."""
    d = np.abs((coord / period + 0.5) % 1.0 - 0.5) * period  # distance to the nearest line centre
    half = width / 2.0
    return np.clip((half + texel / 2 - d) / texel, 0.0, 1.0).astype(np.float32)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a[None, None, :] * (1 - t[..., None]) + b[None, None, :] * t[..., None]


def albedo_map(material: Material, u0: float, v0: float, nu: int, nv: int, texel: float) -> np.ndarray:
    """Albedo ``[nv, nu, 3]`` float32 of ``material`` at texel centres ``(u0 + (i + .5) texel, v0 + (j + .5) texel)``.

    The pattern is anchored at the plane's own coordinates, so two maps of the same surface agree where they
    overlap. ``texel`` sets the finest detail kept (patterns finer than a texel are averaged out).
    """
    if nu < 1 or nv < 1 or texel <= 0:
        raise ValueError(f"albedo_map needs nu, nv >= 1 and texel > 0, got {nu}, {nv}, {texel}")
    rng = np.random.default_rng(material.seed)  # scalar pattern parameters only (drawn in a fixed order)
    key = material.seed
    u = (u0 + (np.arange(nu) + 0.5) * texel).astype(np.float64)
    v = (v0 + (np.arange(nv) + 0.5) * texel).astype(np.float64)
    c = material.colors.astype(np.float32)
    s = material.strength
    fam = material.family
    if fam == PHOTO:
        img = _photo_albedo(material, u, v, texel)
    elif fam == "paint":
        n = _fbm(key, u, v, material.scale, 3, texel)
        img = c[0][None, None, :] * (1 + s * (n - 0.5) * 2)[..., None]
    elif fam == "concrete":
        n = _fbm(key, u, v, material.scale, 5, texel)
        blot = _value_noise(key + 1, u, v, material.scale * 4)
        img = _mix(c[0], c[1], np.clip(n * 1.4 - 0.2 + 0.4 * (blot - 0.5), 0, 1) * s * 4)
        img *= (1 + 0.08 * (_speckle(key + 2, u, v, texel) - 0.5))[..., None]
    elif fam == "wood":
        w = material.scale  # plank width across v; planks run along u
        row = np.floor(v / w).astype(np.int64)
        plank_len = w * rng.uniform(4, 10)
        shift = (np.abs(row) * 0.618034 % 1.0) * plank_len  # staggered plank ends
        uu = u[None, :] + shift[:, None]
        jitter = _hash01(np.floor(uu / plank_len), row[:, None], key + 3)  # per-plank tone
        warp = _value_noise(key + 4, u / 6.0, v, 0.05)  # grain meanders slowly along the plank
        period = rng.uniform(0.006, 0.02)
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (v[:, None] + 0.03 * warp) / period)
        rings = rings**3 if period > 2 * texel else np.full_like(rings, 0.35)
        t = np.clip(0.15 + 0.5 * rings * s + 0.35 * (jitter - 0.5) * s, 0, 1).astype(np.float32)
        img = _mix(c[0], c[1], t)
        seam = np.maximum(_line_mask(v, w, 0.003, texel)[:, None], _line_mask(uu, plank_len, 0.003, texel))
        img = img * (1 - seam[..., None]) + c[2][None, None, :] * seam[..., None]
    elif fam == "tiles":
        size = material.scale
        aspect = 1.0 if material.seed % 3 else 2.0
        su, sv = size * aspect, size
        grout_w = 0.002 + 0.02 * size
        jitter = _hash01(np.floor(u / su)[None, :], np.floor(v / sv)[:, None], key + 3)
        img = _mix(c[0], c[1], (jitter * s * 5).clip(0, 1).astype(np.float32))
        img *= (1 + s * 0.5 * (_fbm(key, u, v, size / 2, 3, texel) - 0.5))[..., None]
        grout = np.maximum(_line_mask(u, su, grout_w, texel)[None, :], _line_mask(v, sv, grout_w, texel)[:, None])
        img = img * (1 - grout[..., None]) + c[2][None, None, :] * grout[..., None]
    elif fam == "bricks":
        bl = material.scale
        bh = bl * rng.uniform(0.28, 0.36)
        mortar = 0.01
        row = np.floor(v / bh).astype(np.int64)
        uu = u[None, :] + (row[:, None] % 2) * bl / 2
        jitter = _hash01(np.floor(uu / bl), row[:, None], key + 3)
        n = _fbm(key, u, v, bl / 3, 3, texel)
        img = _mix(c[0], c[1], np.clip(jitter * s * 3 + (n - 0.5) * s, 0, 1).astype(np.float32))
        m = np.maximum(_line_mask(v, bh, mortar, texel)[:, None], _line_mask(uu, bl, mortar, texel))
        img = img * (1 - m[..., None]) + c[2][None, None, :] * m[..., None]
    elif fam == "carpet":
        low = _fbm(key, u, v, material.scale, 3, texel)
        speck = _speckle(key + 2, u, v, texel)
        t = np.clip(0.5 * low + s * (speck - 0.5) * 1.5, 0, 1)
        img = _mix(c[0], c[1], t.astype(np.float32))
    elif fam == "wallpaper":
        w = material.scale
        if material.seed % 2:  # stripes of two widths, running vertically (v is up on walls)
            a = _line_mask(u, w * 3, w, texel)[None, :]
            b = _line_mask(u + w * 1.5, w * 3, w * 0.3, texel)[None, :]
            t = np.broadcast_to(np.clip(a * s + b * 0.5 * s, 0, 1), (nv, nu))
        else:  # a repeating dot motif on a staggered grid
            row = np.floor(v / (2 * w))
            uu = u[None, :] + (row[:, None] % 2) * w
            du = (uu / (2 * w) % 1.0 - 0.5) * 2 * w
            dv = np.broadcast_to(((v / (2 * w)) % 1.0 - 0.5)[:, None] * 2 * w, du.shape)
            r = np.sqrt(du * du + dv * dv)
            t = np.clip((0.45 * w + texel / 2 - r) / texel, 0, 1) * s
        img = _mix(c[0], c[1], np.asarray(t, np.float32))
        img *= (1 + 0.02 * (_fbm(key, u, v, 0.5, 2, texel) - 0.5))[..., None]
    else:
        raise ValueError(f"unknown material family {fam!r}")
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def texture_grid(u_range: tuple[float, float], v_range: tuple[float, float], texel: float,
                 max_texels: int = 1 << 18) -> tuple[float, float, int, int, float]:
    """``(u0, v0, nu, nv, texel)`` of a texel grid covering a surface's (u, v) extent with a one-texel border;
    ``texel`` grows for very large surfaces so the grid stays under ``max_texels``."""
    du = max(u_range[1] - u_range[0], texel)
    dv = max(v_range[1] - v_range[0], texel)
    texel = max(texel, float(np.sqrt(du * dv / max_texels)))
    nu = int(np.ceil(du / texel)) + 2
    nv = int(np.ceil(dv / texel)) + 2
    return u_range[0] - texel, v_range[0] - texel, nu, nv, texel


def mip_texture(level0: np.ndarray, u0: float, v0: float, texel: float, max_levels: int = 6) -> Texture:
    """A :class:`Texture` with box-filtered mip levels of ``level0 [nv, nu, 3]``."""
    level = np.ascontiguousarray(level0, np.float32)
    levels = [level]
    while min(level.shape[:2]) >= 4 and len(levels) < max_levels:
        h, w = (level.shape[0] // 2) * 2, (level.shape[1] // 2) * 2
        level = np.ascontiguousarray(level[:h, :w].reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3)))
        levels.append(level)
    return Texture(levels=tuple(levels), u0=float(u0), v0=float(v0), texel=float(texel))


def build_texture(material: Material, u_range: tuple[float, float], v_range: tuple[float, float], texel: float,
                  max_texels: int = 1 << 18) -> Texture:
    """Albedo texture over a surface's (u, v) extent with a mip pyramid (see :func:`texture_grid`)."""
    u0, v0, nu, nv, texel = texture_grid(u_range, v_range, texel, max_texels)
    return mip_texture(albedo_map(material, u0, v0, nu, nv, texel), u0, v0, texel)


def sample_texture(tex: Texture, u: np.ndarray, v: np.ndarray, footprint: np.ndarray | None = None) -> np.ndarray:
    """Bilinear lookup ``[P, 3]`` at surface coordinates ``u, v [P]``; ``footprint [P]`` (metres per pixel on the
    surface) picks the mip level, so patterns finer than a pixel average out instead of aliasing."""
    out = np.empty((len(u), 3), np.float32)
    if footprint is None:
        lvl = np.zeros(len(u), np.int64)
    else:
        ratio = np.maximum(footprint / tex.texel, 1e-6)
        lvl = np.clip(np.floor(np.log2(ratio) + 0.5), 0, len(tex.levels) - 1).astype(np.int64)
    levels = np.flatnonzero(np.bincount(lvl)) if len(tex.levels) > 1 else np.zeros(1, np.int64)
    for level in levels:
        sel = np.flatnonzero(lvl == level) if len(levels) > 1 else slice(None)
        img = tex.levels[level]
        t = tex.texel * (1 << int(level))
        h, w = img.shape[:2]
        x = np.clip((u[sel] - tex.u0) / t - 0.5, 0, w - 1.001)
        y = np.clip((v[sel] - tex.v0) / t - 0.5, 0, h - 1.001)
        i = x.astype(np.int64)
        j = y.astype(np.int64)
        fx = (x - i).astype(np.float32)[:, None]
        fy = (y - j).astype(np.float32)[:, None]
        flat = img.reshape(-1, 3)
        k = j * w + i  # flat gathers are much cheaper than 2D fancy indexing
        top = np.take(flat, k, axis=0)
        top += (np.take(flat, k + 1, axis=0) - top) * fx
        bot = np.take(flat, k + w, axis=0)
        bot += (np.take(flat, k + w + 1, axis=0) - bot) * fx
        out[sel] = top + (bot - top) * fy
    return out
