"""Planes only one frame has, left out where a frame it was paired with explains the same place with surfaces the
sequence agrees on (``MergeOptions.drop_unconfirmed``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely

from seqplanes import geometry
from seqplanes.fusion.summary import sample_outline
from seqplanes.types import FrameSummary, TrackPlane


def confirmed_cover(
    frame: int, k: int, summaries: Sequence[FrameSummary], world_from_cam: np.ndarray, partner: int,
    confirmed: Sequence[int], *, depth_ratio: float = 1.25, samples: int = 200,
) -> float:
    """Share of plane ``k`` of ``frame`` that a ``partner`` frame sees on its ``confirmed`` planes: sample points of
    its mask, on its plane, moved into the partner's camera, that land on one of those planes no nearer than
    ``1 / depth_ratio`` of the point's depth (the same surface, or one the partner sees through the point; a much
    nearer one would hide it from the partner). Counted over the points that land inside the partner's image in
    front of it; 0 when none does (or the mask has no outline)."""
    sf, sg = summaries[frame], summaries[partner]
    rays = geometry.rays_through(sf.K, sample_outline(sf.outlines[k], samples))
    z_f = geometry.plane_depth_along_rays(rays, sf.normals[k], float(sf.offsets[k]))
    ok = np.isfinite(z_f)
    if not ok.any():
        return 0.0
    X_g = geometry.transform_points(geometry.invert(world_from_cam[partner]) @ world_from_cam[frame],
                                    rays[ok] * z_f[ok][:, None])
    z_s = X_g[:, 2]
    front = z_s > 1e-6
    uv = (X_g[front] / z_s[front][:, None]) @ np.asarray(sg.K, np.float64).T
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= sg.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= sg.height)
    if not inside.any():
        return 0.0
    uv, z_s = uv[inside, :2], z_s[front][inside]
    rays_g = geometry.rays_through(sg.K, uv)
    covered = np.zeros(len(uv), dtype=bool)
    for q in confirmed:
        on = shapely.contains_xy(sg.outlines[q], uv[:, 0], uv[:, 1])
        if on.any():
            z_g = geometry.plane_depth_along_rays(rays_g[on], sg.normals[q], float(sg.offsets[q]))
            covered[on] |= np.isfinite(z_g) & (z_g * depth_ratio >= z_s[on])
    return float(covered.mean())


def drop_unconfirmed(
    merged: Sequence[TrackPlane], summaries: Sequence[FrameSummary], world_from_cam: np.ndarray,
    partners: dict[int, set[int]], *, min_share: float = 0.5, depth_ratio: float = 1.25,
) -> tuple[list[TrackPlane], int]:
    """Leave out the planes that only one frame has where a frame it was paired with sees confirmed surfaces.

    A track of one observation (plane ``k`` of frame ``f``) is dropped when, for some frame paired with ``f``
    (``partners[f]``), at least ``min_share`` of it lands on that frame's planes that other frames confirmed
    (planes in tracks of two or more frames) at the same depth or beyond (:func:`confirmed_cover`): the partner
    saw that place and explained it with surfaces the sequence agrees on, and neither its matcher nor
    re-association (run before) tied the plane to them. Such planes are mostly spurious masks (on held-out
    synthetic video most single-frame tracks overlap no ground-truth plane), and the first-hit rendering of the
    scene lets them hide the surfaces behind them. A plane outside the partner's view, hidden from it by a much
    nearer surface, or where it has no confirmed plane (in sparse pairs a real plane the matcher missed is often
    a single-frame track in the partner too) is kept. Returns ``(kept tracks, number dropped)``.
    """
    confirmed: dict[int, list[int]] = {}  # frame -> its planes in tracks of two or more frames
    for t in merged:
        if len(t.observations) >= 2:
            for g, q in t.observations:
                confirmed.setdefault(g, []).append(q)
    kept, dropped = [], 0
    for t in merged:
        if len(t.observations) == 1:
            f, k = t.observations[0]
            if any(confirmed_cover(f, k, summaries, world_from_cam, g, confirmed[g], depth_ratio=depth_ratio)
                   >= min_share for g in sorted(partners.get(f, ())) if g in confirmed):
                dropped += 1
                continue
        kept.append(t)
    return kept, dropped
