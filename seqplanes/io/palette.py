"""Display colours of plane tracks, shared by the rerun log and the preview so a plane looks the same in both.

Colours are a pure function of the track id (golden-ratio hue steps), so they are stable across runs and files.
"""

from __future__ import annotations

import colorsys

import numpy as np

_GOLDEN = 0.6180339887498949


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
