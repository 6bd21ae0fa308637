"""A ``types.Scene`` as a rerun recording on a ``frame`` timeline (camera, image, plane segmentation, planar depth,
matches, plane meshes, trajectory), and for a video input a ``time`` timeline beside it (the frames' timestamps,
seconds); every rerun call of the project lives here.

Entity layout (stable paths, conventions logged once as static):

* ``world``: ``ViewCoordinates.RDF`` (the world is camera 0's OpenCV frame) and the one ``AnnotationContext``:
  class 0 = non-plane, class ``track_id + 1`` = track ``track_id`` (label ``plane_<track_id>``), class
  ``UNTRACKED`` = a plane that no track holds. A segmentation below ``world`` finds it, so a plane keeps its
  colour in every frame and in 3D.
* ``world/camera``: ``Transform3D`` (world_from_cam) + ``Pinhole`` (RDF), per frame; ``world/camera/rgb``,
  ``world/camera/seg`` (class ids as above), ``world/camera/depth`` (planar depth, metres, 0 = none), all at the
  input resolution (segmentation and depth are upsampled nearest-neighbour from the fused summaries' resolution).
  They draw the scene's fused planes (:func:`frame_planes_drawn`): a tracked plane's pixels on its track's plane,
  so what the recording shows of a plane lies on its mesh in the GLB.
* ``world/matches``: per frame, 3D segments between the centroids of the planes matched to the previous frame.
* ``world/planes/plane_<track_id>``: the track's mesh, logged at the frame where the track is first seen, with its
  texture (its own rectangle of the scene's atlas as ``albedo_texture``) when the scene is textured.
* ``world/trajectory`` (and ``world/gt_trajectory``, Sim(3)-aligned to ours, when ground truth is known): the
  camera path up to the current frame. ``log``: one line of text per frame.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path

import numpy as np

from seqplanes import geometry
from seqplanes.io.atomic import atomic_path
from seqplanes.io.palette import GT_TRAJECTORY_COLOR, TRAJECTORY_COLOR, frustum_depth, track_color
from seqplanes.progress import Progress, no_progress
from seqplanes.types import Frames, PlaneTrack, Scene

UNTRACKED = 65535
NON_PLANE_COLOR = (40, 40, 40)
UNTRACKED_COLOR = (128, 128, 128)
# keypoint matches of a pair by the source its pose was taken from
KEYPOINT_COLORS = {"keypoints": (0, 220, 255), "keypoints-rotation": (200, 120, 255), "network": (255, 80, 80)}


def display_available() -> bool:
    """Whether a viewer window can open here (an X11 or Wayland display is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def class_ids(scene: Scene, i: int) -> np.ndarray:
    """``[P_i + 1]`` lookup table: entry ``k + 1`` is the class id of plane ``k`` of frame ``i``, entry 0 (for
    segmentation value -1) is 0 = non-plane."""
    P = (scene.frame_summaries[i] if scene.frame_summaries else scene.frame_planes[i]).num_planes
    table = np.full(P + 1, UNTRACKED, np.uint16)
    table[0] = 0
    for t in scene.tracks:
        for f, k in t.observations:
            if f == i and 0 <= k < P:
                table[k + 1] = t.track_id + 1
    return table


def _upsample_nearest(a: np.ndarray, height: int, width: int) -> np.ndarray:
    """Nearest-neighbour resize of ``[h, w]`` to ``[height, width]`` with pixel centres aligned."""
    h, w = a.shape
    if (h, w) == (height, width):
        return a
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    return a[rows[:, None], cols[None, :]]


def frame_planes_drawn(scene: Scene, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(segmentation [h, w] int, depth [h, w] float32, centroids [P, 3])`` of frame ``i`` as the recording draws
    it, in the frame's camera: the segments of its fused summary (at the summary's resolution; the network's
    segmentation where the scene has no summaries) on the planes of :meth:`Scene.fused_planes` (a tracked plane on
    its track's plane, the one its mesh is cut from). Depth 0 and a nan centroid where a plane has no pixels."""
    n = scene.num_frames
    if len(scene.frame_summaries) == n:
        summary = scene.frame_summaries[i]
        labels, K = summary.rasterize((summary.width, summary.height)), summary.K
    else:
        fp = scene.frame_planes[i]
        labels, K = np.asarray(fp.segmentation), fp.K
    normals, offsets = scene.fused_planes(i)
    rays = geometry.pixel_rays(K, *labels.shape)
    depth = np.zeros(labels.shape, np.float32)
    centroids = np.full((len(offsets), 3), np.nan)
    for k in range(len(offsets)):
        m = labels == k
        if m.any():
            z = geometry.plane_depth_along_rays(rays[m], normals[k], offsets[k])
            z = np.where(np.isfinite(z), z, 0.0)
            depth[m] = z
            if (z > 0).any():
                centroids[k] = (rays[m][z > 0] * z[z > 0, None]).mean(0)
    return labels, depth, centroids


def _annotation_context(rr, scene: Scene):
    infos = [rr.AnnotationInfo(id=0, label="non-plane", color=NON_PLANE_COLOR)]
    infos += [
        rr.AnnotationInfo(id=int(t.track_id) + 1, label=f"plane_{t.track_id}", color=tuple(track_color(t.track_id)))
        for t in scene.tracks
    ]
    infos.append(rr.AnnotationInfo(id=UNTRACKED, label="untracked plane", color=UNTRACKED_COLOR))
    return rr.AnnotationContext(infos)


def plane_texture(track: PlaneTrack, scene: Scene) -> tuple[np.ndarray, np.ndarray] | None:
    """``(image [h, w, 3] uint8, texcoords [V, 2])`` of a textured track: its rectangle of the scene's atlas and its
    vertices' coordinates in that rectangle (top-left origin, as rerun's); None for an untextured track."""
    atlas = scene.texture
    if atlas is None or track.uv is None or int(track.track_id) not in atlas.rects:
        return None
    x, y, w, h = atlas.rects[int(track.track_id)]
    H, W = atlas.image.shape[:2]
    texcoords = (np.asarray(track.uv, dtype=np.float64) * [W, H] - [x, y]) / [w, h]
    return atlas.image[y:y + h, x:x + w], texcoords.astype(np.float32)


def _plane_mesh(rr, track: PlaneTrack, scene: Scene):
    """A track's ``Mesh3D``: its texture where it has one (each plane carries only its own rectangle of the atlas),
    else the track's palette colour (as its segmentation class)."""
    V = np.asarray(track.vertices, dtype=np.float32)
    F = np.asarray(track.faces, dtype=np.uint32)
    texture = plane_texture(track, scene)
    if texture is not None:
        image, texcoords = texture
        return rr.Mesh3D(vertex_positions=V, triangle_indices=F, vertex_texcoords=texcoords,
                         albedo_texture=np.ascontiguousarray(image))
    return rr.Mesh3D(vertex_positions=V, triangle_indices=F, vertex_colors=np.tile(track_color(track.track_id),
                                                                                   (len(V), 1)))


def _log_all(rec, rr, scene: Scene, frames: Frames | None, progress, jpeg_quality: int | None) -> None:
    n = scene.num_frames
    poses = np.asarray(scene.world_from_cam, dtype=np.float64)
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    rec.log("world", _annotation_context(rr, scene), static=True)

    first_seen: dict[int, list] = {}
    for t in scene.tracks:
        if t.observations and len(t.faces):
            first_seen.setdefault(min(f for f, _ in t.observations), []).append(t)
    pair_into = {p.b: p for p in scene.pairs if p.b == p.a + 1}
    track_of = {(f, k): t.track_id for t in scene.tracks for f, k in t.observations}
    has_planes = len(scene.frame_planes) == n
    fused = len(scene.frame_summaries) == n
    centroids = [None] * n

    gt_aligned = None
    if scene.gt_world_from_cam is not None and np.all(np.isfinite(scene.gt_world_from_cam)):
        s, R, t = geometry.align_sim3_poses(scene.gt_world_from_cam, poses)
        gt_aligned = geometry.apply_sim3_to_poses(s, R, t, scene.gt_world_from_cam)

    plane_distance = frustum_depth(scene)
    if scene.points is not None and len(scene.points):
        rec.log("world/points", rr.Points3D(scene.points, colors=scene.point_colors, radii=0.005), static=True)
    times = [s.time_s for s in scene.frame_sources] if len(scene.frame_sources) == n else None
    for i in progress(range(n), desc="rerun", total=n):
        rec.set_time("frame", sequence=i)
        if times is not None:  # a video: its own clock beside the frame index
            rec.set_time("time", duration=times[i])
        rec.log("world/camera", rr.Transform3D(translation=poses[i, :3, 3], mat3x3=poses[i, :3, :3]))
        rec.log("world/camera", rr.Pinhole(image_from_camera=scene.K, resolution=[scene.width, scene.height],
                                           camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=plane_distance))
        if frames is not None:
            image = rr.Image(np.asarray(frames.images[i]))
            rec.log("world/camera/rgb", image.compress(jpeg_quality=jpeg_quality) if jpeg_quality else image)
        text = f"frame {i}: {scene.names[i]}"
        if has_planes or fused:
            # the fused planes: segments of the fused summary on its tracks' planes, what the meshes were cut from
            labels, depth, cam_centroids = frame_planes_drawn(scene, i)
            num_planes = len(cam_centroids)
            if fused and scene.frame_summaries[i].confidence is not None:
                conf = _upsample_nearest(scene.frame_summaries[i].confidence, scene.height, scene.width)
                rec.log("world/camera/confidence", rr.Image(conf))
            seg = class_ids(scene, i)[labels.astype(np.int64) + 1]
            rec.log("world/camera/seg", rr.SegmentationImage(_upsample_nearest(seg, scene.height, scene.width)))
            depth = _upsample_nearest(np.asarray(depth, dtype=np.float32), scene.height, scene.width)
            rec.log("world/camera/depth", rr.DepthImage(depth, meter=1.0))
            centroids[i] = geometry.transform_points(poses[i], cam_centroids)
            text += f", {num_planes} planes"
            pair = pair_into.get(i)
            strips, colors = [], []
            if pair is not None and centroids[i - 1] is not None:
                for ka, kb in np.asarray(pair.matches, dtype=np.int64).reshape(-1, 2):
                    a, b = centroids[i - 1][ka], centroids[i][kb]
                    if np.all(np.isfinite(a)) and np.all(np.isfinite(b)):
                        strips.append([a, b])
                        tid = track_of.get((i, int(kb)))
                        colors.append(track_color(tid) if tid is not None else UNTRACKED_COLOR)
                text += f", {len(pair.matches)} matches to frame {i - 1}"
            if strips:
                rec.log("world/matches", rr.LineStrips3D(strips, colors=colors, radii=0.01))
            else:
                rec.log("world/matches", rr.Clear(recursive=False))
        pair = pair_into.get(i)
        ev = None if pair is None else pair.evidence
        if ev is not None and ev.inliers is not None and len(ev.inliers):
            # the keypoint matches that support the pair's pose, drawn on this frame as motion from frame i - 1
            color = KEYPOINT_COLORS.get(ev.source, UNTRACKED_COLOR)
            rec.log("world/camera/rgb/keypoint_matches", rr.LineStrips2D(
                np.stack([ev.inliers.xy_b, ev.inliers.xy_a], 1), colors=[color], radii=0.5))
            rec.log("world/camera/rgb/keypoints", rr.Points2D(ev.inliers.xy_b, colors=[color], radii=1.5))
        else:
            rec.log("world/camera/rgb/keypoint_matches", rr.Clear(recursive=False))
            rec.log("world/camera/rgb/keypoints", rr.Clear(recursive=False))
        if ev is not None:
            text += (f", pose from {ev.source} ({ev.inliers_keypoints}/{ev.num_matches} keypoint inliers, network "
                     f"{ev.inliers_network}; {ev.reason})")
        for t in first_seen.get(i, []):
            rec.log(f"world/planes/plane_{t.track_id}", _plane_mesh(rr, t, scene))
        if i >= 1:
            rec.log("world/trajectory", rr.LineStrips3D([poses[: i + 1, :3, 3]], colors=[TRAJECTORY_COLOR]))
            if gt_aligned is not None:
                rec.log("world/gt_trajectory", rr.LineStrips3D([gt_aligned[: i + 1, :3, 3]],
                                                               colors=[GT_TRAJECTORY_COLOR]))
        rec.log("log", rr.TextLog(text, level=rr.TextLogLevel.INFO))


def log_scene(
    scene: Scene,
    frames: Frames | None = None,
    path: str | Path | None = None,
    *,
    spawn: bool = False,
    jpeg_quality: int | None = 90,
    recording_id: str | None = None,
    progress: Progress | None = None,
) -> Path | None:
    """Log ``scene`` (and the colour frames, if given) to a recording at ``path`` and/or a spawned viewer.

    ``path``: an ``.rrd`` written atomically (the stream is closed first, so the footer is there). ``spawn``: also
    start a viewer and stream to it (the caller checks :func:`display_available`). ``jpeg_quality=None`` keeps
    the colour images uncompressed. Returns ``path`` (or None when only streaming to the viewer).
    """
    if path is None and not spawn:
        raise ValueError("log_scene needs a path, spawn=True, or both")
    n = scene.num_frames
    if frames is not None and len(frames) != n:
        raise ValueError(f"frames has {len(frames)} images but the scene has {n} frames")
    import rerun as rr

    progress = progress or no_progress
    rec = rr.RecordingStream("seqplanes", recording_id=recording_id or str(uuid.uuid4()))
    with atomic_path(path, "rerun recording") if path is not None else contextlib.nullcontext() as tmp:
        try:
            if spawn:
                rec.spawn(connect=False)
                sinks = [rr.GrpcSink()] + ([rr.FileSink(str(tmp))] if tmp is not None else [])
                rec.set_sinks(*sinks)
            else:
                rec.save(str(tmp))
            _log_all(rec, rr, scene, frames, progress, jpeg_quality)
        finally:
            # closing the stream writes the footer; an .rrd without it reads only as a "legacy" file
            rec.disconnect()
    return Path(path) if path is not None else None


def read_frames_per_entity(path: str | Path) -> dict[str, set[int]]:
    """``{entity path: set of frame indices}`` of an .rrd (for tests and checks)."""
    from rerun.chunk import RrdReader

    frames: dict[str, set[int]] = {}
    for chunk in RrdReader(str(path)).store().stream():
        if "frame" in chunk.timeline_names:
            frames.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().column("frame").to_pylist())
    return frames
