"""How the exporters draw a scene, shared by the GLB, the rerun log and the preview so it looks the same in all:
colours of plane tracks, cameras and trajectories, and the size of the camera frustums.

Track colours are a pure function of the track id (golden-ratio hue steps), so they are stable across runs and files.
"""

from __future__ import annotations

import colorsys

import numpy as np

from seqplanes.types import Scene

_GOLDEN = 0.6180339887498949

# RGB of the camera frustums (the first camera stands out) and of the estimated and ground-truth trajectories
CAMERA_COLOR = (40, 90, 220)
FIRST_CAMERA_COLOR = (220, 40, 40)
TRAJECTORY_COLOR = (255, 150, 0)
GT_TRAJECTORY_COLOR = (40, 200, 80)


def track_color(track_id: int) -> np.ndarray:
    """``[3]`` uint8 RGB of a track id: well-separated hues, alternating saturation/value for neighbours."""
    if track_id < 0:
        raise ValueError(f"track ids are >= 0, got {track_id}")
    h = (0.11 + track_id * _GOLDEN) % 1.0
    s = 0.55 if track_id % 2 else 0.75
    v = 0.95 if (track_id // 2) % 2 else 0.80
    return np.round(np.array(colorsys.hsv_to_rgb(h, s, v)) * 255).astype(np.uint8)


def track_colors(track_ids) -> np.ndarray:
    """``[T, 3]`` uint8 colours of ``track_ids`` ``[T]``."""
    return np.stack([track_color(int(t)) for t in track_ids]) if len(track_ids) else np.zeros((0, 3), np.uint8)


def frustum_depth(scene: Scene) -> float:
    """A frustum size (metres) that reads well: 1/20 of the scene's extent, between 5 cm and 50 cm."""
    pts = [np.asarray(scene.world_from_cam)[:, :3, 3]]
    pts += [np.asarray(t.vertices).reshape(-1, 3) for t in scene.tracks]
    pts = np.concatenate(pts)
    extent = float(np.linalg.norm(pts.max(0) - pts.min(0))) if len(pts) > 1 else 0.0
    return float(np.clip(0.05 * extent, 0.05, 0.5)) if extent > 0 else 0.2
