"""Ray-cast rendering of a generated room with open3d: colour, z-depth, global plane ids and per-frame planes.

All surfaces form one ``RaycastingScene`` geometry (one BVH: much faster to trace than hundreds of small
geometries); a hit's triangle maps to its surface index (and plane id) and to the triangle within the surface.
Shading is Lambertian from the room's point lights (with shadow rays) plus ambient, then a camera model. The
lights are static, so a planar surface's irradiance is view-independent: it is baked once per surface (shadow
rays from a coarse grid of surface points, bilinear in between: soft shadow edges and a little contact
darkening) into that surface's texture, and a frame costs one ray cast plus one texture lookup per pixel.
Curved objects are shaded per pixel (smooth normals, their own shadow rays). Meshes (catalogue furniture) are
planes (baked as above, their albedo per triangle or from a material) plus non-planar parts whose light is baked
per triangle corner, on both sides, and interpolated. Surfaces with ``gloss`` add a mild view-dependent highlight
of the point lights (no shadow test). ``CameraDrift`` is the camera of one video: its exposure follows the scene
with a lag and its white balance drifts, instead of independent per-frame jitter. An ``Exposure`` integrates
several rays per pixel (stratified sub-pixel positions, each at its own instant while the camera turns): anti-aliased
edges and texture, and the motion blur of a hand-held camera; ``Shutter`` draws one per frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from seqplanes.geometry import invert, so3_exp, transform_plane
from seqplanes.synth.materials import Texture, albedo_map, build_texture, mip_texture, sample_texture, texture_grid
from seqplanes.synth.scenes import Room

INVALID = o3d.t.geometry.RaycastingScene.INVALID_ID


@dataclass(frozen=True)
class RenderedFrame:
    """One rendered view with its exact ground truth (all in the camera frame of this view unless named)."""

    image: np.ndarray  # [H, W, 3] uint8 sRGB
    depth: np.ndarray  # [H, W] float32 z-depth in metres, 0 = no hit
    plane_ids: np.ndarray  # [H, W] uint16 global plane id, 0 = non-plane or no hit
    K: np.ndarray  # [3, 3]
    world_from_cam: np.ndarray  # [4, 4]
    ids: np.ndarray  # [P] int64 visible plane ids, ascending
    areas: np.ndarray  # [P] int64 pixel count of each visible plane
    normals: np.ndarray  # [P, 3] camera-frame unit normals (pointing away from the camera)
    offsets: np.ndarray  # [P] camera-frame distances d > 0 (n . X = d)

    @property
    def params(self) -> np.ndarray:
        """``p = n / d`` ``[P, 3]`` of the visible planes."""
        return self.normals / self.offsets[:, None]


# R2 low-discrepancy sequence (the plastic number): stratified sub-pixel offsets for any sample count
_R2 = 1.32471795724474602596


@dataclass(frozen=True)
class Exposure:
    """What one frame's shutter integrates: ``samples`` rays per pixel at stratified sub-pixel offsets (an R2
    sequence), sample ``k`` at instant ``(k + 0.5) / samples - 0.5`` of the exposure, while the camera turns by
    ``rotation`` (axis-angle in its own frame, radians, over the whole exposure) about its centre. One sample and no
    rotation is the single ray through each pixel centre. The ground truth is always that centre ray at mid-exposure.
    """

    samples: int = 1
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if int(self.samples) < 1:
            raise ValueError(f"Exposure.samples must be >= 1, got {self.samples}")

    @property
    def is_single_ray(self) -> bool:
        return self.samples == 1 and not any(self.rotation)

    def rays(self, world_from_cam: np.ndarray, K: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(world_from_cam, K)`` of every sample: the pose turned to its instant, the principal point moved so
        that pixel ``(u, v)`` samples ``(u + dx, v + dy)`` of the mid-exposure camera."""
        n = int(self.samples)
        out = []
        for k in range(n):
            dx, dy = ((0.5 + (k + 0.5) / _R2) % 1.0) - 0.5, ((0.5 + (k + 0.5) / _R2 ** 2) % 1.0) - 0.5
            if n == 1:
                dx = dy = 0.0
            Kk = np.array(K, np.float64)
            Kk[0, 2] -= dx
            Kk[1, 2] -= dy
            T = np.array(world_from_cam, np.float64)
            if any(self.rotation):
                t = (k + 0.5) / n - 0.5
                T[:3, :3] = T[:3, :3] @ so3_exp(t * np.asarray(self.rotation, np.float64))
            out.append((T, Kk))
        return out


@dataclass(frozen=True)
class Shutter:
    """The distribution a synthetic camera draws each frame's ``Exposure`` from: ``samples`` rays per pixel, and
    with probability ``blur_prob`` a turn during the exposure that smears the image centre by a length uniform in
    ``(0, max_blur_px]`` pixels, in a uniform direction, with a little roll. Real hand-held and head-worn video
    blurs like this (rotation dominates at room distances); the defaults leave rendering as it was."""

    samples: int = 1
    max_blur_px: float = 0.0
    blur_prob: float = 0.5

    def __post_init__(self):
        if int(self.samples) < 1:
            raise ValueError(f"Shutter.samples must be >= 1, got {self.samples}")
        if self.max_blur_px < 0 or not 0.0 <= self.blur_prob <= 1.0:
            raise ValueError(f"Shutter: max_blur_px must be >= 0 and blur_prob in [0, 1], got {self.max_blur_px} "
                             f"and {self.blur_prob}")
        if self.max_blur_px > 0 and self.samples < 2:
            raise ValueError("Shutter: motion blur needs samples >= 2 (the instants of the exposure)")

    def draw(self, rng: np.random.Generator, K: np.ndarray) -> Exposure:
        """One frame's exposure (always the same four draws from ``rng``, whatever the outcome)."""
        u, length, phi = rng.random(), rng.uniform(0.0, 1.0), rng.uniform(0.0, 2 * math.pi)
        roll = rng.normal(0.0, 0.1)
        if self.max_blur_px <= 0 or u >= self.blur_prob:
            return Exposure(int(self.samples))
        theta = (1.0 - length) * self.max_blur_px / float(K[0, 0])  # (0, max]: 1 - U[0, 1) is never 0
        # turning about the camera's y axis moves the image along x, about x along y
        rotation = (theta * math.sin(phi), theta * math.cos(phi), theta * roll)
        return Exposure(int(self.samples), rotation)

    @property
    def is_default(self) -> bool:
        """One ray per pixel and no blur: rendering exactly as without a shutter."""
        return self == Shutter()

    def exposures(self, rng: np.random.Generator, K: np.ndarray, n: int) -> list[Exposure | None]:
        """The exposures of ``n`` consecutive frames, drawn from ``rng`` (a stream of their own, so other draws
        never move); ``None`` for each with the default shutter (the plain render, bit for bit)."""
        return [None] * n if self.is_default else [self.draw(rng, K) for _ in range(n)]


class RoomRenderer:
    """Renders views of one room. Textures are built lazily (first time a surface is seen) and cached.

    ``texel`` is the finest texture detail in metres (match it to the pixel footprint: ~1 cm at 640x480,
    ~2.5 cm at 256x192); ``lightmap_texel`` the spacing of baked irradiance samples (default max(3 texel,
    3 cm)); ``nthreads`` is passed to open3d (0 = all cores).
    """

    def __init__(self, room: Room, texel: float = 0.01, nthreads: int = 0, lightmap_texel: float | None = None,
                 occlusion_rays: int | None = None):
        self.room = room
        # ambient occlusion of the ambient term (corners, under tables, behind furniture): catalogue rooms only by
        # default, so procedural rooms render as they always did
        if occlusion_rays is None:
            occlusion_rays = 12 if room.info.get("style") == "catalogue" else 0
        self.occlusion_rays = int(occlusion_rays)
        self.texel = float(texel)
        self.lightmap_texel = float(lightmap_texel) if lightmap_texel is not None else max(3 * self.texel, 0.03)
        self.nthreads = int(nthreads)
        self.scene = o3d.t.geometry.RaycastingScene()
        counts = np.array([len(s.vertices) for s in room.surfaces], np.int64)
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
        V = np.concatenate([s.vertices for s in room.surfaces]).astype(np.float32)
        T = np.concatenate([s.triangles.astype(np.int64) + o for s, o in zip(room.surfaces, offsets)])
        ntri = np.array([len(s.triangles) for s in room.surfaces], np.int64)
        self.tri_surface = np.repeat(np.arange(len(room.surfaces)), ntri)  # [T_all] surface of each triangle
        self.tri_local = np.arange(len(T)) - np.repeat(np.cumsum(ntri) - ntri, ntri)  # its index in the surface
        self.scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(T.astype(np.uint32)))
        self.plane_id_of = np.array([s.plane_id for s in room.surfaces] + [0], np.uint16)  # last entry: no hit
        self.world_normals = np.array([s.normal for s in room.surfaces], np.float64)
        self._textures: dict[int, Texture] = {}
        self._corner_light: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._uv_densities: dict[int, np.ndarray] = {}
        lo, hi = room.floor_polygon.min(axis=0), room.floor_polygon.max(axis=0)
        zs = (0.0, room.height)
        self._room_box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in zs])
        planes = [s for s in room.surfaces if s.is_plane]
        self._plane_normals = np.zeros((int(self.plane_id_of.max()) + 1, 3))
        self._plane_offsets = np.zeros(int(self.plane_id_of.max()) + 1)
        for s in planes:
            self._plane_normals[s.plane_id] = s.normal
            self._plane_offsets[s.plane_id] = s.offset

    # ---------------------------------------------------------------------------------------------

    def texture(self, k: int) -> Texture:
        """The (cached) texture of surface ``k``: baked radiance (albedo x irradiance) for planes, albedo for
        curved objects; planar ones are clipped to the room's bounding box."""
        tex = self._textures.get(k)
        if tex is None:
            s = self.room.surfaces[k]
            (u0, u1), (v0, v1) = s.uv_extent()
            if not s.is_plane:
                tex = build_texture(s.material, (u0, u1), (v0, v1), self.texel)
            else:
                # overhanging helper quads (slopes, steps) reach far outside the room: clip them
                bu, bv = s.uv(self._room_box)
                u0, u1 = max(u0, float(bu.min())), min(u1, float(bu.max()))
                v0, v1 = max(v0, float(bv.min())), min(v1, float(bv.max()))
                gu0, gv0, nu, nv, texel = texture_grid((u0, u1), (v0, v1), self.texel)
                if s.tri_albedo is not None:  # albedo per triangle, applied per pixel: bake light only
                    albedo = np.ones((nv, nu, 3), np.float32)
                else:
                    albedo = albedo_map(s.material, gu0, gv0, nu, nv, texel)
                light = s.emission if s.emission > 0 else self._baked_irradiance(s, gu0, gv0, nu, nv, texel)
                tex = mip_texture(albedo * light, gu0, gv0, texel)
            self._textures[k] = tex
        return tex

    def _baked_irradiance(self, s, u0: float, v0: float, nu: int, nv: int, texel: float) -> np.ndarray:
        """Irradiance ``[nv, nu, 3]`` on the texel grid of plane ``s``, computed every ``step`` texels (about
        ``lightmap_texel``) and bilinearly interpolated: shadow edges come out soft, as under real lamps. Ambient
        occlusion, smoother still, is sampled every ``2 step`` texels or 8 cm, whichever is coarser."""
        step = max(1, int(round(self.lightmap_texel / texel)))
        facing = (-s.normal).astype(np.float32)  # the stored normal points away from the visible side
        openness = None
        if self.occlusion_rays:
            ao_step = max(2 * step, int(round(0.08 / texel)))
            Xa, ka, kva = self._plane_grid(s, u0, v0, nu, nv, texel, ao_step)
            ao = self.openness(Xa, np.broadcast_to(facing, Xa.shape)).reshape(kva, ka, 1)
            Xc, ku, kv = self._plane_grid(s, u0, v0, nu, nv, texel, step)
            openness = _upsample(ao, ao_step / step, kv, ku).reshape(-1)
        X, ku, kv = self._plane_grid(s, u0, v0, nu, nv, texel, step)
        coarse = self.irradiance(X, np.broadcast_to(facing, X.shape), openness=openness).reshape(kv, ku, 3)
        return _upsample(coarse, step, nv, nu)

    @staticmethod
    def _plane_grid(s, u0: float, v0: float, nu: int, nv: int, texel: float, step: int):
        """World points ``[kv * ku, 3]`` float32 every ``step`` texels of plane ``s``'s texel grid, ``ku``, ``kv``."""
        ku = (nu - 1 + step - 1) // step + 1
        kv = (nv - 1 + step - 1) // step + 1
        uc = u0 + texel * (0.5 + step * np.arange(ku))
        vc = v0 + texel * (0.5 + step * np.arange(kv))
        X = (s.origin[None, None, :] + uc[None, :, None] * s.axis_u[None, None, :]
             + vc[:, None, None] * s.axis_v[None, None, :]).reshape(-1, 3)
        return X.astype(np.float32), ku, kv

    def corner_light(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cached light of non-planar mesh surface ``k``: ``(front [V, 3], back [V, 3], face normals [T, 3])``,
        irradiance at each triangle corner (pulled 5% towards the triangle's centre, so a shadow edge along a
        crease does not catch it) for the corner normal and its opposite."""
        hit = self._corner_light.get(k)
        if hit is None:
            s = self.room.surfaces[k]
            V = s.vertices.reshape(-1, 3, 3)
            X = (V + 0.05 * (V.mean(axis=1, keepdims=True) - V)).reshape(-1, 3)
            N = np.asarray(s.vertex_normals, np.float32)
            X = X.astype(np.float32)
            # corners are dense: fewer occlusion rays each, and the (mostly hidden) back side reuses the front's
            ao = self.openness(X, N, rays=6) if self.occlusion_rays else None
            front = self.irradiance(X, N, openness=ao)
            back = self.irradiance(X, -N, openness=ao)
            fn = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
            hit = (front, back, fn.astype(np.float32))
            self._corner_light[k] = hit
        return hit

    def irradiance(self, X: np.ndarray, normal: np.ndarray, shadows: bool = True,
                   openness: np.ndarray | None = None) -> np.ndarray:
        """Irradiance ``[P, 3]`` at world points ``X [P, 3]`` with unit normals ``[P, 3]`` facing the lit side:
        ambient (times ``0.3 + 0.7 openness``: ambient occlusion, computed here when the renderer has occlusion
        rays and none is given) plus every point light that the normal faces and no geometry blocks."""
        X = np.asarray(X, np.float32)
        normal = np.asarray(normal, np.float32)
        amb = self.room.ambient.astype(np.float32)
        irr = amb[None, :] * (0.85 + 0.15 * normal[:, 2:3])  # a hint of sky-from-above in the ambient term
        if openness is None and self.occlusion_rays and shadows and len(X):
            openness = self.openness(X, normal)
        if openness is not None:
            irr *= (0.3 + 0.7 * np.asarray(openness, np.float32))[:, None]
        origin = X + normal * np.float32(1e-3)  # leave the surface before testing for occluders
        for Lp, Lrgb in zip(self.room.lights.astype(np.float32), self.room.light_rgb.astype(np.float32)):
            Lv = Lp - X
            dist2 = np.einsum("ij,ij->i", Lv, Lv)
            ndotl = np.einsum("ij,ij->i", normal, Lv) / np.sqrt(dist2)
            lit = np.flatnonzero(ndotl > 0)
            if lit.size == 0:
                continue
            # softened inverse-square falloff: a lamp is not a mathematical point next to the ceiling
            e = np.zeros(len(X), np.float32)
            e[lit] = ndotl[lit] / (dist2[lit] + np.float32(0.25))
            if shadows:
                sray = np.concatenate([origin[lit], Lv[lit]], axis=1)
                occ = self.scene.test_occlusions(o3d.core.Tensor(sray), tnear=0.0, tfar=0.999,
                                                 nthreads=self.nthreads).numpy()
                e[lit[occ]] = 0.0
            irr += e[:, None] * Lrgb[None, :]
        return irr

    def openness(self, X: np.ndarray, normal: np.ndarray, reach: float = 0.5, rays: int | None = None) -> np.ndarray:
        """Share ``[P]`` of ``rays`` (default ``occlusion_rays``) cosine-distributed rays over each point's
        hemisphere that travel ``reach`` metres unblocked: 1 in the open, less in corners and under furniture
        (ambient occlusion). The ray pattern is fixed, turned about the normal by a golden-angle step per point:
        deterministic."""
        k = int(rays or self.occlusion_rays)
        X = np.asarray(X, np.float32)
        normal = np.asarray(normal, np.float32)
        i = np.arange(k) + 0.5
        r, phi = np.sqrt(i / k), i * 2.399963  # a spiral: cosine-weighted directions
        local = np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(1 - r * r)], -1).astype(np.float32)  # [k, 3]
        n = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        a = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0, 0, 1.0]], np.float32), np.array([[1.0, 0, 0]], np.float32))
        t1 = np.cross(n, a)
        t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)
        t2 = np.cross(n, t1)
        turn = (np.arange(len(X)) * 2.399963).astype(np.float32)
        c, s = np.cos(turn)[:, None], np.sin(turn)[:, None]
        u1, u2 = c * t1 + s * t2, -s * t1 + c * t2
        d = (local[None, :, 0:1] * u1[:, None] + local[None, :, 1:2] * u2[:, None] + local[None, :, 2:3] * n[:, None])
        o = np.broadcast_to((X + n * np.float32(2e-3))[:, None], d.shape)
        rays = np.concatenate([o, d], axis=-1).reshape(-1, 6).astype(np.float32)
        occ = self.scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=float(reach),
                                         nthreads=self.nthreads).numpy().reshape(len(X), k)
        return 1.0 - occ.mean(axis=1, dtype=np.float32)

    def cast(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> dict:
        """Raw ray cast: ``rays [H, W, 6]``, ``t_hit [H, W]`` (= z-depth, inf = miss), ``gid [H, W]`` (-1 = miss),
        ``prim [H, W]`` triangle index within the surface, ``bary [H, W, 2]``."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        cam_from_world = invert(world_from_cam)
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(np.asarray(K, np.float64)), o3d.core.Tensor(cam_from_world), int(width), int(height))
        out = self.scene.cast_rays(rays, nthreads=self.nthreads)
        gid, prim = self._surface_hits(out)
        return {"rays": rays.numpy(), "t_hit": out["t_hit"].numpy(), "gid": gid, "prim": prim,
                "bary": out["primitive_uvs"].numpy()}

    def _surface_hits(self, out) -> tuple[np.ndarray, np.ndarray]:
        """``(surface index, triangle within that surface)`` of cast results (-1 and 0 where nothing is hit)."""
        hit = out["geometry_ids"].numpy() != INVALID
        tri = np.where(hit, out["primitive_ids"].numpy(), 0).astype(np.int64)
        return np.where(hit, self.tri_surface[tri], -1), np.where(hit, self.tri_local[tri], 0)

    def probe(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int):
        """Geometry only: ``(depth [H, W] float32, 0 = no hit; surface index [H, W] int64, -1 = no hit)``, the
        cheap render used to measure view overlap and view quality."""
        cam_from_world = invert(world_from_cam)
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(np.asarray(K, np.float64)), o3d.core.Tensor(cam_from_world), int(width), int(height))
        out = self.scene.cast_rays(rays, nthreads=self.nthreads)
        t = out["t_hit"].numpy()
        gid, _ = self._surface_hits(out)
        return np.where(np.isfinite(t), t, 0.0).astype(np.float32), gid

    def camera_planes(self, world_from_cam: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame ``(normals [P, 3], offsets [P])`` of global plane ids ``[P]`` (d > 0 convention)."""
        ids = np.asarray(ids, np.int64)
        return transform_plane(invert(world_from_cam), self._plane_normals[ids], self._plane_offsets[ids])

    # ---------------------------------------------------------------------------------------------

    def render(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int,
               rng: np.random.Generator | None = None, shadows: bool = True,
               camera: CameraDrift | None = None, exposure: Exposure | None = None) -> RenderedFrame:
        """Render colour and ground truth. ``rng`` drives the per-frame camera effects (exposure, white balance,
        noise); ``None`` gives a clean image with fixed exposure. ``camera`` (one per video) replaces the
        per-frame draws with a camera whose settings drift along the video (then ``rng`` is not used).
        ``exposure``: several rays per pixel over the exposure (anti-aliasing, motion blur); the colour is their
        mean radiance, the ground truth the centre ray's."""
        world_from_cam = np.asarray(world_from_cam, np.float64)
        c = self.cast(world_from_cam, K, width, height)
        t = c["t_hit"].reshape(-1)
        gid = c["gid"].reshape(-1)
        hit = gid >= 0
        depth = np.where(hit, t, 0.0).astype(np.float32)
        plane_ids = self.plane_id_of[gid]  # gid -1 indexes the trailing 0
        rays = c["rays"].reshape(-1, 6)
        if exposure is None or exposure.is_single_ray:
            radiance = self._shade(rays, t, gid, c["prim"].reshape(-1), c["bary"].reshape(-1, 2), K, shadows)
        else:
            radiance = sum(self.radiance(Tk, Kk, width, height, shadows).reshape(-1, 3)
                           for Tk, Kk in exposure.rays(world_from_cam, K)) / np.float32(exposure.samples)
        image = _camera_model(radiance.reshape(height, width, 3), rng, camera)

        counts = np.bincount(plane_ids, minlength=len(self._plane_offsets))
        counts[0] = 0
        ids = np.flatnonzero(counts)
        areas = counts[ids]
        normals, offsets = self.camera_planes(world_from_cam, ids)
        return RenderedFrame(image=image, depth=depth.reshape(height, width),
                             plane_ids=plane_ids.reshape(height, width), K=np.asarray(K, np.float64),
                             world_from_cam=world_from_cam, ids=ids.astype(np.int64), areas=areas.astype(np.int64),
                             normals=normals, offsets=offsets)

    def radiance(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                 shadows: bool = True) -> np.ndarray:
        """Linear scene radiance ``[H, W, 3]`` float32 before the camera model (view-consistent by design)."""
        c = self.cast(np.asarray(world_from_cam, np.float64), K, width, height)
        rad = self._shade(c["rays"].reshape(-1, 6), c["t_hit"].reshape(-1), c["gid"].reshape(-1),
                          c["prim"].reshape(-1), c["bary"].reshape(-1, 2), K, shadows)
        return rad.reshape(height, width, 3)

    def _shade(self, rays, t, gid, prim, bary, K, shadows: bool) -> np.ndarray:
        """Linear radiance ``[P, 3]`` of every ray: baked radiance for planes, albedo x irradiance (per pixel) for
        curved objects."""
        n_px = len(t)
        out = np.zeros((n_px, 3), np.float32)
        # work on hit pixels sorted by surface, so each surface is one contiguous slice (no fancy indexing)
        order = np.argsort(gid, kind="stable")
        first = int(np.searchsorted(gid[order], 0))
        order = order[first:]
        if order.size == 0:
            return out
        g = gid[order]
        d = rays[order, 3:6]
        th = t[order]
        X = rays[order, 0:3] + th[:, None] * d
        dnorm = np.sqrt(np.einsum("ij,ij->i", d, d))
        f = float(K[0, 0])
        rad = np.empty((len(order), 3), np.float32)
        glossy: list = []  # (start, end, surface) of planes with a highlight, shaded together after the loop
        starts = np.concatenate([[0], np.flatnonzero(np.diff(g)) + 1])  # g is sorted: runs of one surface
        ends = np.append(starts[1:], len(order))
        for k, a, b in zip(g[starts], starts, ends):
            s = self.room.surfaces[int(k)]
            if s.is_mesh:
                rad[a:b] = self._shade_mesh(int(k), order[a:b], prim, bary, d[a:b], th[a:b] * dnorm[a:b] / f)
                continue
            if s.is_plane:
                cos = np.abs(d[a:b] @ s.normal.astype(np.float32)) / dnorm[a:b]
            else:  # smooth shading: barycentric blend of the vertex normals
                tri = s.triangles[prim[order[a:b]]]
                w1, w2 = bary[order[a:b], 0:1], bary[order[a:b], 1:2]
                vn = s.vertex_normals.astype(np.float32)
                n = (1 - w1 - w2) * vn[tri[:, 0]] + w1 * vn[tri[:, 1]] + w2 * vn[tri[:, 2]]
                n /= np.maximum(np.sqrt((n * n).sum(1, keepdims=True)), 1e-12)
                n[(n * d[a:b]).sum(1) > 0] *= -1  # face the camera
                cos = np.abs((n * d[a:b]).sum(1)) / dnorm[a:b]
            u, v = s.uv(X[a:b])
            # metres of surface per pixel: z |d| / f, growing by 1/cos at grazing angles (capped: mips are isotropic)
            footprint = th[a:b] * dnorm[a:b] / (f * np.maximum(cos, 0.25))
            rad[a:b] = sample_texture(self.texture(int(k)), u, v, footprint)
            if s.tri_albedo is not None:
                rad[a:b] *= s.tri_albedo[prim[order[a:b]]]
            if s.tri_texture is not None:
                rad[a:b] *= self._uv_modulation(int(k), prim[order[a:b]], bary[order[a:b]], footprint)
            if s.gloss > 0:
                glossy.append((a, b, s))
            if not s.is_plane:
                rad[a:b] *= self.irradiance(X[a:b], n, shadows)
        if glossy:
            idx = np.concatenate([np.arange(a, b) for a, b, _ in glossy])
            n = np.concatenate([np.broadcast_to(-s.normal.astype(np.float32), (b - a, 3)) for a, b, s in glossy])
            g = np.concatenate([np.full(b - a, s.gloss, np.float32) for a, b, s in glossy])
            rad[idx] += self._specular(X[idx], d[idx] / dnorm[idx, None], n, g)
        out[order] = rad
        return out

    def _uv_density(self, k: int) -> np.ndarray:
        """``[T]`` texture-coordinate units per metre of each triangle of uv-textured surface ``k`` (cached)."""
        dens = self._uv_densities.get(k)
        if dens is None:
            s = self.room.surfaces[k]
            P = np.asarray(s.vertices, np.float64)[s.triangles]
            world = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1)
            e1, e2 = s.tri_uv[:, 1] - s.tri_uv[:, 0], s.tri_uv[:, 2] - s.tri_uv[:, 0]
            dens = np.sqrt(np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) / np.maximum(world, 1e-12))
            self._uv_densities[k] = dens
        return dens

    def _uv_modulation(self, k: int, tri: np.ndarray, bary: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """``[N, 3]`` texture modulation of the albedo at hits on triangles ``tri [N]`` (barycentric ``bary [N, 2]``)
        of uv-textured surface ``k``, each filtered to its pixel's ``footprint [N]`` (metres); 1 where untextured."""
        s = self.room.surfaces[k]
        out = np.ones((len(tri), 3), np.float32)
        ti = s.tri_texture[tri]
        if not (ti >= 0).any():
            return out
        w1, w2 = bary[:, 0:1], bary[:, 1:2]
        c = s.tri_uv[tri]
        uv = (1 - w1 - w2) * c[:, 0] + w1 * c[:, 1] + w2 * c[:, 2]
        dens = self._uv_density(k)[tri]
        for t in np.unique(ti[ti >= 0]):
            sel = np.flatnonzero(ti == t)
            tex = s.textures[int(t)]
            out[sel] = tex.sample(uv[sel], footprint[sel] * dens[sel] * max(tex.levels[0].shape[:2]))
        return out

    def _shade_mesh(self, k: int, idx: np.ndarray, prim: np.ndarray, bary: np.ndarray, d: np.ndarray,
                    footprint: np.ndarray) -> np.ndarray:
        """Radiance of the pixels ``idx`` on non-planar mesh surface ``k``: triangle albedo (x its uv texture,
        filtered to the pixel ``footprint`` in metres) x the corner light of the side seen, blended
        barycentrically."""
        s = self.room.surfaces[k]
        front, back, fn = self.corner_light(k)
        tri = prim[idx]
        back_side = np.einsum("ij,ij->i", fn[tri], d) > 0
        w1, w2 = bary[idx, 0:1], bary[idx, 1:2]
        c = 3 * tri
        irr = np.where(back_side[:, None],
                       (1 - w1 - w2) * back[c] + w1 * back[c + 1] + w2 * back[c + 2],
                       (1 - w1 - w2) * front[c] + w1 * front[c + 1] + w2 * front[c + 2])
        albedo = s.tri_albedo[tri]
        if s.tri_texture is not None:
            albedo = albedo * self._uv_modulation(k, tri, bary[idx], footprint)
        return albedo * irr

    def _specular(self, X: np.ndarray, view_dir: np.ndarray, n: np.ndarray, gloss: np.ndarray,
                  shininess: float = 40.0) -> np.ndarray:
        """Blinn-Phong highlights ``[P, 3]`` of the point lights at points ``X`` of planes with normals ``n``
        (either side), times ``gloss [P]``; unshadowed, so kept mild."""
        n = np.where((np.einsum("ij,ij->i", view_dir, n) > 0)[:, None], -n, n)  # towards the camera
        out = np.zeros((len(X), 3), np.float32)
        for Lp, Lrgb in zip(self.room.lights.astype(np.float32), self.room.light_rgb.astype(np.float32)):
            Lv = Lp - X
            dist2 = np.einsum("ij,ij->i", Lv, Lv)
            ld = Lv / np.sqrt(dist2)[:, None]
            ndl = np.einsum("ij,ij->i", ld, n)
            h = ld - view_dir
            h /= np.maximum(np.sqrt(np.einsum("ij,ij->i", h, h)), 1e-6)[:, None]
            ndh = np.maximum(np.einsum("ij,ij->i", h, n), 0.0)
            out += (np.where(ndl > 0, ndh**shininess * ndl, 0.0) / (dist2 + np.float32(0.25)))[:, None] * Lrgb
        return out * gloss[:, None]


def _upsample(coarse: np.ndarray, step: float, nv: int, nu: int) -> np.ndarray:
    """Bilinear interpolation of samples ``[kv, ku, C]`` taken every ``step`` cells onto ``[nv, nu, C]`` cells."""
    kv, ku = coarse.shape[:2]
    fi = np.arange(nu) / step
    i0 = np.minimum(fi.astype(np.int64), ku - 2) if ku > 1 else np.zeros(nu, np.int64)
    fx = (fi - i0).astype(np.float32)[None, :, None] if ku > 1 else np.zeros((1, nu, 1), np.float32)
    fj = np.arange(nv) / step
    j0 = np.minimum(fj.astype(np.int64), kv - 2) if kv > 1 else np.zeros(nv, np.int64)
    fy = (fj - j0).astype(np.float32)[:, None, None] if kv > 1 else np.zeros((nv, 1, 1), np.float32)
    i1 = np.minimum(i0 + 1, ku - 1)
    j1 = np.minimum(j0 + 1, kv - 1)
    rows0 = coarse[j0]
    rows1 = coarse[j1]
    top = rows0[:, i0] * (1 - fx) + rows0[:, i1] * fx
    bot = rows1[:, i0] * (1 - fx) + rows1[:, i1] * fx
    return top * (1 - fy) + bot * fy


def _tone_lut(n: int = 4096) -> np.ndarray:
    """uint8 sRGB of linear values ``4 (i / (n - 1))^2``: soft shoulder above 0.8, then the sRGB curve."""
    x = 4.0 * (np.arange(n) / (n - 1)) ** 2
    x = np.where(x < 0.8, x, 0.8 + 0.2 * np.tanh((x - 0.8) / 0.2))
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.clip(np.round(srgb * 255.0), 0, 255).astype(np.uint8)


_LUT = _tone_lut()


class CameraDrift:
    """The camera of one video: vignetting, blur and noise levels fixed, white balance drifting slowly, and an
    auto-exposure that moves a fraction ``lag`` of the way to the scene's target each frame (turning towards a
    bright window darkens the next frames gradually) plus a slowly wandering exposure bias. Real captures vary
    like this along a video; independent per-frame jitter does not. Deterministic in ``rng`` and the frames."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.vign = float(rng.uniform(0.0, 0.35))
        self.blur = float(rng.uniform(0.0, 0.2))
        self.shot, self.read = float(rng.uniform(1e-4, 1.5e-3)), float(rng.uniform(1e-6, 1e-5))
        self.log_gains = rng.normal(0.0, 0.03, 3)
        self.lag = float(rng.uniform(0.3, 0.7))
        self.bias = float(rng.normal(0.0, 0.12))
        self.log_exposure: float | None = None
        self.exposures: list[float] = []  # the exposure of every frame so far (for tests and reports)

    def next(self, ref: float) -> tuple[float, np.ndarray]:
        """``(scale, gains [3])`` of the next frame whose 80th-percentile radiance is ``ref``."""
        target = math.log(0.6 / max(ref, 1e-6)) + self.bias
        if self.log_exposure is None:
            self.log_exposure = target
        else:
            self.log_exposure += self.lag * (target - self.log_exposure)
        self.bias += float(self.rng.normal(0.0, 0.03))
        self.log_gains = self.log_gains + self.rng.normal(0.0, 0.004, 3)
        gains = np.exp(self.log_gains).astype(np.float32)
        self.exposures.append(math.exp(self.log_exposure))
        return math.exp(self.log_exposure), gains / gains.mean()


def _camera_model(radiance: np.ndarray, rng: np.random.Generator | None,
                  camera: CameraDrift | None = None) -> np.ndarray:
    """Exposure, white balance, vignetting, optical blur, sensor noise and sRGB encoding -> ``[H, W, 3]`` uint8."""
    H, W, _ = radiance.shape
    lum = radiance[::2, ::2] @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    ref = float(np.percentile(lum, 80)) if lum.size else 1.0
    if camera is not None:
        scale, gains = camera.next(ref)
        vign, blur, shot, read = camera.vign, camera.blur, camera.shot, camera.read
        rng = camera.rng
        x = radiance * (gains * np.float32(scale))
    else:
        if rng is None:
            exposure, gains, vign, blur, shot, read = 0.6, np.ones(3, np.float32), 0.0, 0.0, 0.0, 0.0
        else:
            exposure = 0.6 * float(np.exp(rng.normal(0.0, 0.12)))
            gains = np.exp(rng.normal(0.0, 0.03, 3)).astype(np.float32)
            gains /= gains.mean()
            vign = rng.uniform(0.0, 0.35)
            blur = rng.uniform(0.0, 0.2)
            shot, read = rng.uniform(1e-4, 1.5e-3), rng.uniform(1e-6, 1e-5)
        x = radiance * (gains * np.float32(exposure / max(ref, 1e-6)))
    # in-place steps from here on: this runs once per frame on W x H x 3 floats
    if vign > 0:
        xx = ((np.arange(W, dtype=np.float32) + 0.5 - W / 2) / (W / 2)) ** 2
        yy = ((np.arange(H, dtype=np.float32) + 0.5 - H / 2) / (H / 2)) ** 2
        x *= (1.0 - np.float32(vign / 2) * (yy[:, None] + xx[None, :]))[..., None]
    if blur > 0:  # a slight optical blur also softens the one-ray-per-pixel jaggies
        b = np.float32(blur)
        for axis in (1, 0):
            core = x[:, 1:-1] if axis == 1 else x[1:-1]
            tmp = (x[:, :-2] + x[:, 2:]) if axis == 1 else (x[:-2] + x[2:])
            tmp *= b
            core *= 1 - 2 * b
            core += tmp
    if rng is not None:
        # shot + read noise with the variance of a Gaussian; uniform draws are ~10x cheaper than normal ones
        np.maximum(x, 0, out=x)
        sigma = x * np.float32(shot)
        sigma += np.float32(read)
        np.sqrt(sigma, out=sigma)
        n = rng.random(x.shape, dtype=np.float32)
        n -= np.float32(0.5)
        n *= sigma
        n *= np.float32(math.sqrt(12.0))
        x += n
    # tone curve + sRGB through a table indexed in the square-root domain (fine steps in the shadows)
    np.clip(x, 0.0, 4.0, out=x)
    x *= np.float32(0.25)
    np.sqrt(x, out=x)
    x *= np.float32(len(_LUT) - 1)
    x += np.float32(0.5)
    return _LUT[x.astype(np.int32)]
