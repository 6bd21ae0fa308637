"""Camera poses of a sequence from its pair predictions (world = camera 0).

Each frame is posed along one path of pairs from frame 0. With keypoint verification a pair's pose is either the
keypoints' (a fraction of a degree on video) or the network's (degrees); the path a frame takes avoids the
network-posed pairs wherever keypoint-posed pairs go around them (the bridges ``pipeline.predict`` adds across such a
pair, or ``extra_pairs``), and otherwise follows the adjacent pairs ``(i, i + 1)``, as plain chaining does.

Refinement of single pairs lives in ``refine.py``, the joint adjustment of all poses against keypoint tracks in
``bundle.py``.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence

import numpy as np

from seqplanes import geometry
from seqplanes.features.verify import keypoint_posed
from seqplanes.types import PairPrediction


def _edge_cost(pair: PairPrediction) -> tuple[int, float] | None:
    """``(network-posed pairs, frame span)`` a pair adds to a path; None: not used for chaining. A non-adjacent pair
    is used only when keypoints posed it, and costs half a frame more than the adjacent pairs it spans, so it is
    taken only to avoid a network-posed pair."""
    span = pair.b - pair.a
    if span == 1:
        return (0 if keypoint_posed(pair) else 1, 1.0)
    return (0, span + 0.5) if keypoint_posed(pair) else None


def chain_poses(pairs: Sequence[PairPrediction], num_frames: int) -> np.ndarray:
    """``world_from_cam [n, 4, 4]``, ``world_from_cam[0] = I``, each frame posed along its cheapest path of pairs.

    A path's cost is the number of network-posed pairs on it, then its frame span (:func:`_edge_cost`), so with only
    adjacent pairs, or with every pair keypoint-posed, this is plain chaining:
    ``world_from_cam[i+1] = world_from_cam[i] @ cam_a_from_cam_b`` of pair ``(i, i+1)``. Pairs are walked in
    either direction. Other pairs enter through the tracks and the bundle adjustment. Raises ``ValueError`` when a
    frame is connected to frame 0 by no pair.
    """
    edges: dict[int, list[tuple[tuple[int, float], int, np.ndarray]]] = {i: [] for i in range(num_frames)}
    for p in pairs:
        cost = _edge_cost(p)
        if cost is None:
            continue
        T = np.asarray(p.cam_a_from_cam_b, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"pair ({p.a}, {p.b}) cam_a_from_cam_b must be [4, 4], got {T.shape}")
        # re-projecting onto SO(3) keeps float round-off from accumulating over long chains
        T = geometry.make_pose(geometry.orthonormalize(T[:3, :3]), T[:3, 3])
        edges[p.a].append((cost, p.b, T))  # world_from_cam[b] = world_from_cam[a] @ T
        edges[p.b].append((cost, p.a, geometry.invert(T)))
    out = np.tile(np.eye(4), (num_frames, 1, 1))
    done = np.zeros(num_frames, bool)
    heap: list = [((0, 0.0), 0, 0, np.eye(4))]  # (cost, frame, tie-breaker, world_from_cam)
    count = 1
    while heap:
        cost, i, _, pose = heapq.heappop(heap)
        if done[i]:
            continue
        done[i], out[i] = True, pose
        for (net, span), j, T in edges[i]:
            if not done[j]:
                heapq.heappush(heap, ((cost[0] + net, cost[1] + span), j, count, geometry.compose(pose, T)))
                count += 1
    if num_frames and not done.all():
        i = int(np.flatnonzero(~done)[0])
        raise ValueError(f"frame {i} is connected to frame 0 by no pair: chain_poses needs the adjacent pair "
                         f"({i - 1}, {i}); it is missing")
    return out
