"""How well a textured scene shows its frames: the scene's meshes rendered with their atlas into a frame's camera
(first hit of the meshes, both sides: ``io.preview.TrackCaster``; the atlas sampled bilinearly) against the frame.

:func:`render_textured` draws one view; :func:`rendered_error` is the mean absolute difference (0-255, over the
three channels) on the pixels a textured plane covers, optionally only where a mask (e.g. the ground-truth planes)
allows. On exact ground truth it measures the texturing alone (sampling, blending, visibility); on a reconstruction
it also pays for the geometry's and poses' errors (a wall in the wrong place shows the wrong pixels).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from seqplanes import geometry
from seqplanes.fusion.photometric import sample
from seqplanes.io.preview import TrackCaster
from seqplanes.types import Scene


def uv_map(vertices: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``[4, 2]`` affine map of a planar mesh's world points ``[x, y, z, 1]`` to its texture coordinates (fit to its
    vertices; exact for texture coordinates that are an affine function of the plane's points, as
    ``fusion.texture`` makes them)."""
    A = np.column_stack([np.asarray(vertices, dtype=np.float64), np.ones(len(vertices))])
    M, *_ = np.linalg.lstsq(A, np.asarray(uv, dtype=np.float64), rcond=None)
    return M


def render_textured(scene: Scene, i: int, scale: float = 1.0, caster: TrackCaster | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb [h, w, 3] float32, track [h, w] int)`` of frame ``i``'s view of the textured meshes at ``scale`` of
    its size: each pixel's first hit (``track`` its track id, -1 where no mesh or an untextured one) and the atlas
    colour there (nan where ``track`` is -1). ``caster``: the scene's ``TrackCaster`` (built here if not given)."""
    if scene.texture is None:
        raise ValueError("render_textured: the scene has no texture")
    w, h = max(1, round(scene.width * scale)), max(1, round(scene.height * scale))
    K = geometry.scale_intrinsics(scene.K, w / scene.width, h / scene.height)
    world_from_cam = np.asarray(scene.world_from_cam[i], dtype=np.float64)
    hits = (caster or TrackCaster(scene)).cast(world_from_cam, K, w, h, cull_back=False)
    X = geometry.transform_points(world_from_cam, geometry.pixel_rays(K, h, w) * hits.depth[..., None])
    image = scene.texture.image
    H, W = image.shape[:2]
    channels = [np.ascontiguousarray(image[..., c], dtype=np.float32) for c in range(3)]
    rgb = np.full((h, w, 3), np.nan, np.float32)
    track = np.full((h, w), -1, np.int64)
    for g, t in enumerate(scene.tracks):
        m = hits.track == g
        if t.uv is None or not m.any():
            continue
        uv = np.column_stack([X[m], np.ones(int(m.sum()))]) @ uv_map(t.vertices, t.uv)
        xy = (uv * [W, H]).astype(np.float32)
        rgb[m] = np.stack([sample(c, xy) for c in channels], -1)
        track[m] = t.track_id
    track[np.isnan(rgb).any(-1)] = -1
    return rgb, track


def rendered_error(scene: Scene, images, frames=None, *, mask=None, scale: float = 1.0) -> dict:
    """Mean absolute error (0-255) of the textured meshes rendered into each frame of ``frames`` (default all)
    against ``images[i]``, over the pixels a textured plane covers (and ``mask(i)`` allows: ``[H, W]`` bool at the
    image size, e.g. the ground-truth plane pixels). Returns ``{"mae", "per_frame", "coverage"}`` (coverage: the
    share of the allowed pixels the textured planes cover)."""
    frames = range(scene.num_frames) if frames is None else frames
    total = count = allowed = 0
    per_frame = {}
    caster = TrackCaster(scene)
    for i in frames:
        rgb, track = render_textured(scene, i, scale, caster)
        h, w = track.shape
        image = np.asarray(images[i], dtype=np.float32)
        image = geometry.nearest_resize(image, w, h) if image.shape[:2] != (h, w) else image
        ok = track >= 0
        allow = np.ones_like(ok) if mask is None else geometry.nearest_resize(np.asarray(mask(i)), w, h).astype(bool)
        ok &= allow
        err = np.abs(rgb[ok] - image[ok]).mean(-1)
        per_frame[int(i)] = float(err.mean()) if len(err) else float("nan")
        total, count, allowed = total + float(err.sum()), count + int(ok.sum()), allowed + int(allow.sum())
    return {"mae": total / max(count, 1), "per_frame": per_frame, "coverage": count / max(allowed, 1)}


def flat_colours(scene: Scene) -> Scene:
    """``scene`` with each plane's chart of its atlas painted the plane's mean colour: what ``--no-texture`` shows,
    rendered the same way (the baseline the textures are scored against)."""
    image = scene.texture.image.copy()
    for t in scene.tracks:
        if t.track_id in scene.texture.rects:
            x, y, w, h = scene.texture.rects[t.track_id]
            image[y:y + h, x:x + w] = t.color
    return dataclasses.replace(scene, texture=dataclasses.replace(scene.texture, image=image))
