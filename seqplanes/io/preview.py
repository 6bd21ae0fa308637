"""``--preview scene.png``: a picture of a reconstruction, the plane meshes ray-cast with open3d in track colours
from a bird's-eye view and from the first camera (beside the first frame), frustums and trajectory drawn on top.
:class:`TrackCaster` is the one ray-caster of track meshes (the scene-depth metric, ``eval.scene_depth``, uses it).

Planes are drawn one-sided, facing the cameras that saw them, so the dollhouse view looks into the room through
walls and ceilings that face away from the viewer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqplanes import geometry
from seqplanes.io.atomic import atomic_path
from seqplanes.io.palette import (
    CAMERA_COLOR,
    FIRST_CAMERA_COLOR,
    GT_TRAJECTORY_COLOR,
    TRAJECTORY_COLOR,
    frustum_depth,
    track_color,
)
from seqplanes.types import Scene

BACKGROUND = (246, 246, 244)
_MAX_PASSES = 8  # how many back faces a ray may pass through before giving up


def scene_up(world_from_cam: np.ndarray) -> np.ndarray:
    """World "up" ``[3]``: minus the mean of the cameras' y axes (OpenCV y points down; people hold cameras level)."""
    down = np.asarray(world_from_cam)[:, :3, 1].mean(0)
    n = np.linalg.norm(down)
    return -down / n if n > 1e-9 else np.array([0.0, -1.0, 0.0])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``world_from_cam`` ``[4, 4]`` of an OpenCV camera at ``eye`` looking at ``target`` with ``up`` roughly up."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, float), z)
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: any right vector will do
        x = np.cross(z, [1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return geometry.make_pose(np.stack([x, y, z], axis=1), eye)


def _facing_normals(scene: Scene) -> np.ndarray:
    """``[T, 3]`` track normals flipped to point towards the mean centre of the cameras that observed them."""
    centres = np.asarray(scene.world_from_cam)[:, :3, 3]
    out = []
    for t in scene.tracks:
        n = np.asarray(t.normal, dtype=np.float64)
        frames = [f for f, _ in t.observations if 0 <= f < len(centres)] or [0]
        side = float(np.mean(centres[frames] @ n - t.offset))
        out.append(n if side >= 0 else -n)
    return np.array(out).reshape(-1, 3)


@dataclass(frozen=True)
class TrackHits:
    """What each pixel's ray hits in a ray cast of a scene's track meshes (:func:`cast_tracks`)."""

    track: np.ndarray  # [H, W] int64: index into scene.tracks of the plane hit first, -1 = no hit
    depth: np.ndarray  # [H, W] float64: z-depth of that hit in the view's camera frame (scene units), 0 = no hit
    facing: np.ndarray  # [H, W] float64: |cos| of the angle between the ray and the plane's normal, 0 = no hit


class TrackCaster:
    """The track meshes of a scene (world frame) in an open3d ``RaycastingScene``, built once and cast from any
    number of pinhole views (:meth:`cast`)."""

    def __init__(self, scene: Scene):
        import open3d as o3d

        self._o3d = o3d
        self.with_faces = np.array([i for i, t in enumerate(scene.tracks) if len(t.faces)], np.int64)
        self.facing = _facing_normals(scene)  # [T, 3], all tracks
        self._rs = None
        if len(self.with_faces):
            self._rs = o3d.t.geometry.RaycastingScene()
            for i in self.with_faces:
                t = scene.tracks[i]
                self._rs.add_triangles(o3d.core.Tensor(np.asarray(t.vertices, np.float32)),
                                       o3d.core.Tensor(np.asarray(t.faces, np.uint32)))

    def cast(self, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int,
             cull_back: bool = True) -> TrackHits:
        """One ray per pixel centre of the camera ``world_from_cam`` with ``K`` at ``width x height``: the first
        plane each ray hits and its depth.

        With ``cull_back`` a plane is only seen from the side of the cameras that observed it; rays pass through
        its back (how a dollhouse view sees into a room). Without, every mesh is two-sided."""
        n_rays = height * width
        track = np.full(n_rays, -1, np.int64)
        depth = np.zeros(n_rays)
        cos = np.zeros(n_rays)
        if self._rs is not None:
            o3d = self._o3d
            cam_from_world = geometry.invert(world_from_cam)
            # float32 [N, 6]: origin, direction; the directions' camera-frame z is 1, so a t_hit is z-depth gained
            rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
                o3d.core.Tensor(np.asarray(K, np.float64)), o3d.core.Tensor(cam_from_world), width, height
            ).numpy().reshape(-1, 6)
            eps = 1e-4 * max(1.0, float(np.linalg.norm(np.asarray(world_from_cam)[:3, 3])))
            todo = np.arange(n_rays)
            travelled = np.zeros(n_rays)  # z-depth of the restart point of rays that passed a back face
            current = rays
            for _ in range(_MAX_PASSES):
                out = self._rs.cast_rays(o3d.core.Tensor(current))
                gid = out["geometry_ids"].numpy().astype(np.int64)
                hit = gid != o3d.t.geometry.RaycastingScene.INVALID_ID
                thit = out["t_hit"].numpy().astype(np.float64)
                front = hit.copy()
                if cull_back:
                    normals = self.facing[self.with_faces[gid[hit]]]
                    front[hit] = np.einsum("ij,ij->i", normals, current[hit, 3:]) < 0
                done = todo[front]
                track[done] = self.with_faces[gid[front]]
                depth[done] = travelled[done] + thit[front]
                back = hit & ~front
                if not back.any():
                    break
                # a back face: go on from just behind it
                step = thit[back] + eps
                todo = todo[back]
                travelled[todo] += step
                current = current[back].copy()
                current[:, :3] += current[:, 3:] * step[:, None].astype(np.float32)
            got = np.flatnonzero(track >= 0)
            d = rays[got, 3:].astype(np.float64)
            cos[got] = np.abs(np.einsum("ij,ij->i", self.facing[track[got]], d)) / np.sqrt(np.einsum("ij,ij->i", d, d))
        shape = (height, width)
        return TrackHits(track.reshape(shape), depth.reshape(shape), cos.reshape(shape))


def cast_tracks(scene: Scene, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                cull_back: bool = True) -> TrackHits:
    """:meth:`TrackCaster.cast` of a caster built for this one view."""
    return TrackCaster(scene).cast(world_from_cam, K, width, height, cull_back=cull_back)


def render_planes(scene: Scene, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                  cull_back: bool = True) -> np.ndarray:
    """``[H, W, 3]`` uint8 ray-cast of the track meshes seen by a pinhole camera (headlight shading), culled as
    :meth:`TrackCaster.cast` says."""
    image = np.empty((height, width, 3), np.uint8)
    image[:] = BACKGROUND
    if not scene.tracks:
        return image
    hits = cast_tracks(scene, world_from_cam, K, width, height, cull_back=cull_back)
    colors = np.stack([track_color(t.track_id) for t in scene.tracks]).astype(np.float64)
    got = hits.track >= 0
    shade = hits.facing[got]
    image[got] = np.clip(colors[hits.track[got]] * (0.45 + 0.55 * shade)[:, None], 0, 255).astype(np.uint8)
    return image


def _clip_and_project(P0: np.ndarray, P1: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray, near: float):
    """2D segments ``[M, 2, 2]`` of world segments ``[M, 3]`` -> ``[M, 3]``, clipped to z > near."""
    A = geometry.transform_points(cam_from_world, P0)
    B = geometry.transform_points(cam_from_world, P1)
    keep = (A[:, 2] > near) | (B[:, 2] > near)
    A, B = A[keep], B[keep]
    for X, Y in ((A, B), (B, A)):
        behind = X[:, 2] <= near
        s = (near - X[behind, 2]) / (Y[behind, 2] - X[behind, 2])
        X[behind] = X[behind] + s[:, None] * (Y[behind] - X[behind])
    ua, _ = geometry.project_points(K, A)
    ub, _ = geometry.project_points(K, B)
    return np.stack([ua, ub], axis=1)


def _draw_overlay(draw, scene: Scene, world_from_view: np.ndarray, K: np.ndarray, gt_aligned,
                  frustums: bool = True) -> None:
    cam_from_world = geometry.invert(world_from_view)
    near = 0.02
    depth = frustum_depth(scene)
    poses = np.asarray(scene.world_from_cam)
    corners = geometry.frustum_corners(scene.K, scene.width, scene.height, depth)
    edges = [(4, i) for i in range(4)] + [(i, (i + 1) % 4) for i in range(4)]
    for trajectory, color in ((gt_aligned, GT_TRAJECTORY_COLOR), (poses, TRAJECTORY_COLOR)):
        if trajectory is None or len(trajectory) < 2:
            continue
        c = trajectory[:, :3, 3]
        for (x0, y0), (x1, y1) in _clip_and_project(c[:-1], c[1:], cam_from_world, K, near):
            draw.line([(x0, y0), (x1, y1)], fill=color, width=3)
    if not frustums:
        return
    # cameras last-to-first so the first one (red) is on top
    for i in reversed(range(len(poses))):
        pts = geometry.transform_points(poses[i], np.vstack([corners, np.zeros(3)]))
        P0 = np.array([pts[a] for a, _ in edges])
        P1 = np.array([pts[b] for _, b in edges])
        color = FIRST_CAMERA_COLOR if i == 0 else CAMERA_COLOR
        for (x0, y0), (x1, y1) in _clip_and_project(P0, P1, cam_from_world, K, near):
            draw.line([(x0, y0), (x1, y1)], fill=color, width=2 if i == 0 else 1)


def _drawn(image: np.ndarray) -> int:
    return int(np.any(image != BACKGROUND, axis=-1).sum())


def render_dollhouse(scene: Scene, world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int):
    """``(image, two_sided)``: :func:`render_planes` with back faces culled, unless that leaves under 30% of
    what a two-sided render shows (planes whose normals all face away, e.g. from a poor model): then two-sided."""
    culled = render_planes(scene, world_from_cam, K, width, height)
    both = render_planes(scene, world_from_cam, K, width, height, cull_back=False)
    if _drawn(culled) < 0.3 * _drawn(both):
        return both, True
    return culled, False


def birds_eye_pose(scene: Scene, fov_deg: float = 55.0, elevation_deg: float = 60.0) -> np.ndarray:
    """``world_from_cam`` of a view from above and behind the first camera that frames planes and cameras."""
    poses = np.asarray(scene.world_from_cam)
    pts = [poses[:, :3, 3]] + [np.asarray(t.vertices).reshape(-1, 3) for t in scene.tracks if len(t.vertices)]
    pts = np.concatenate(pts)
    lo, hi = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 0.5)
    up = scene_up(poses)
    forward = poses[0, :3, 2] - np.dot(poses[0, :3, 2], up) * up  # first camera's view, made horizontal
    forward = forward / np.linalg.norm(forward) if np.linalg.norm(forward) > 1e-6 else np.cross(up, [1.0, 0, 0])
    dist = 1.15 * radius / math.sin(math.radians(fov_deg) / 2)
    el = math.radians(elevation_deg)
    eye = centre + dist * (math.sin(el) * up - math.cos(el) * forward)
    return look_at(eye, centre, up)


def render_preview(scene: Scene, path: str | Path, *, first_image: np.ndarray | None = None,
                   panel_width: int = 480) -> Path:
    """Write the preview PNG of ``scene`` at ``path`` atomically: bird's-eye view | first camera view | the first
    frame (when ``first_image`` ``[H, W, 3]`` uint8 is given). Returns the path."""
    from PIL import Image, ImageDraw

    pw = int(panel_width)
    ph = max(1, round(pw * scene.height / scene.width))
    sx, sy = pw / scene.width, ph / scene.height
    gt_aligned = None
    if scene.gt_world_from_cam is not None and np.all(np.isfinite(scene.gt_world_from_cam)):
        gt_aligned = geometry.apply_sim3_to_poses(
            *geometry.align_sim3_poses(scene.gt_world_from_cam, scene.world_from_cam), scene.gt_world_from_cam)

    f = (pw / 2) / math.tan(math.radians(55.0) / 2)
    K_bird = np.array([[f, 0, pw / 2], [0, f, ph / 2], [0, 0, 1.0]])
    bird = birds_eye_pose(scene)
    K_cam = geometry.scale_intrinsics(scene.K, sx, sy)
    panels = []
    # from camera 0 the next cameras' frustums would fill the picture: the trajectory alone is drawn there
    views = ((bird, K_bird, "bird's-eye", True), (np.asarray(scene.world_from_cam)[0], K_cam, "camera 0", False))
    for pose, K, title, frustums in views:
        if frustums:
            pixels, two_sided = render_dollhouse(scene, pose, K, pw, ph)
            title += " (two-sided)" if two_sided else ""
        else:
            pixels = render_planes(scene, pose, K, pw, ph)
        im = Image.fromarray(pixels)
        draw = ImageDraw.Draw(im)
        _draw_overlay(draw, scene, pose, K, gt_aligned, frustums=frustums)
        draw.text((8, 6), title, fill=(0, 0, 0))
        panels.append(im)
    if first_image is not None:
        im = Image.fromarray(np.asarray(first_image, np.uint8)).resize((pw, ph), Image.BILINEAR)
        ImageDraw.Draw(im).text((8, 6), f"frame 0: {scene.names[0]}", fill=(255, 255, 255))
        panels.append(im)
    footer = 22
    out = Image.new("RGB", (pw * len(panels) + 4 * (len(panels) - 1), ph + footer), (255, 255, 255))
    for j, im in enumerate(panels):
        out.paste(im, (j * (pw + 4), 0))
    legend = (f"{scene.num_frames} frames, {len(scene.pairs)} pairs, {len(scene.tracks)} plane tracks   "
              "red: camera 0, blue: cameras, orange: trajectory" + (", green: ground truth" if gt_aligned is not None
                                                                    else ""))
    ImageDraw.Draw(out).text((8, ph + 5), legend, fill=(0, 0, 0))
    path = Path(path)
    with atomic_path(path, "preview") as tmp:
        out.save(tmp, format="PNG")
    return path
