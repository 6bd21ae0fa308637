"""Camera poses of a sequence from its pair predictions: chaining the adjacent relative poses (world = camera 0).

Refinement of single pairs lives in ``refine.py``, the joint adjustment of all poses and planes in ``adjust.py``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from seqplanes import geometry
from seqplanes.types import PairPrediction


def chain_poses(pairs: Sequence[PairPrediction], num_frames: int) -> np.ndarray:
    """``world_from_cam [n, 4, 4]`` from the adjacent pairs ``(i, i+1)``; ``world_from_cam[0] = I``.

    ``world_from_cam[i+1] = world_from_cam[i] @ cam_a_from_cam_b`` of pair ``(i, i+1)``. Other pairs (extra
    edges) are ignored here; they enter through the tracks and the global adjustment. Raises ``ValueError``
    when an adjacent pair is missing.
    """
    adjacent = {p.a: p for p in pairs if p.b == p.a + 1}
    out = np.tile(np.eye(4), (num_frames, 1, 1))
    for i in range(num_frames - 1):
        if i not in adjacent:
            raise ValueError(f"chain_poses needs the adjacent pair ({i}, {i + 1}); it is missing")
        T = np.asarray(adjacent[i].cam_a_from_cam_b, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"pair ({i}, {i + 1}) cam_a_from_cam_b must be [4, 4], got {T.shape}")
        # re-projecting onto SO(3) keeps float round-off from accumulating over long chains
        T = geometry.make_pose(geometry.orthonormalize(T[:3, :3]), T[:3, 3])
        out[i + 1] = geometry.compose(out[i], T)
    return out

