"""Rotation averaging of a sequence's cameras, the start of the keypoint bundle adjustment (``fusion/bundle.py``).

The chain strings pair rotations together, and on slow hand-held motion each adjacent pair is a near-pure rotation
fitted to matches whose small parallax the rotation absorbs: on a held-out synthetic pan every pair's rotation was
0.2 deg off in the same sense, 7 deg after 40 frames, and the bundle adjustment, started from there, stayed in that
valley (docs/architecture.md, "Rotation averaging"). Frames several apart see the same points with more parallax:
their essential matrix on the tracks' common points is about 0.1 deg off whatever the span. So the tracks' frames
``span`` apart (:data:`SPANS`) are posed on their common points (pycolmap's five-point LO-RANSAC), and pycolmap's
rotation averaging (GLOMAP's: a maximum spanning tree, L1, then IRLS) takes those relative rotations with the
keypoint-posed pairs' and gives every frame its rotation; the chain's camera centres are kept. Each connected group
of frames (by those relative rotations) is averaged alone and turned to where the chain has its first frame; frames in
no group of three keep the chain's rotation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from seqplanes import geometry
from seqplanes.colmap_runtime import import_pycolmap
from seqplanes.features.sift import SiftMatcher
from seqplanes.features.verify import keypoint_posed
from seqplanes.types import PairPrediction

SPANS = (4, 8)  # frame spans posed on the tracks' common points


@dataclass(frozen=True)
class RelativeRotation:
    """``R`` of ``cam_a_from_cam_b`` and the matches behind it (the weight of the spanning tree)."""

    a: int
    b: int
    R: np.ndarray  # [3, 3]
    matches: int


@dataclass(frozen=True)
class AveragedRotations:
    """What :func:`average_rotations` returns."""

    world_from_cam: np.ndarray  # [n, 4, 4] the input's camera centres, the averaged rotations
    relative: int  # relative rotations averaged
    from_tracks: int  # of them, the poses of frames ``span`` apart on the tracks' common points
    frames: int  # frames whose rotation was averaged (the others keep the input's)
    change_deg: float  # the largest change of a frame's rotation from the input's


def span_rotations(frame: np.ndarray, point: np.ndarray, xy: np.ndarray, K: np.ndarray, n: int,
                   spans: Sequence[int] = SPANS, min_points: int = 20, max_error_px: float = 1.0
                   ) -> list[RelativeRotation]:
    """The relative rotations of the frames ``a, a + span`` (each ``span`` of ``spans``) that see ``min_points`` or
    more common track points (observation ``o``: point ``point[o]`` in frame ``frame[o]`` at ``xy[o]``), posed on
    them (essential matrix, Sampson ``max_error_px``) with as many inliers."""
    seen = sparse.csr_matrix((np.arange(1, len(frame) + 1), (frame, point)), shape=(n, int(point.max(initial=-1)) + 1))
    size = (int(np.ceil(2 * K[0, 2])), int(np.ceil(2 * K[1, 2])))  # a PINHOLE camera's size: only K matters
    rows = [seen.getrow(i) for i in range(n)]
    out = []
    for span in spans:
        for a in range(n - span):
            row_a, row_b = rows[a], rows[a + span]
            common = np.intersect1d(row_a.indices, row_b.indices, assume_unique=True)
            if len(common) < min_points:
                continue
            obs_a = np.asarray(row_a[:, common].todense()).ravel() - 1
            obs_b = np.asarray(row_b[:, common].todense()).ravel() - 1
            est = SiftMatcher.relative_pose(xy[obs_a], xy[obs_b], K, K, size, size, max_error_px, seed=a,
                                            min_trials=100)
            if est is not None and est.inliers.sum() >= min_points:
                out.append(RelativeRotation(a, a + span, est.cam_a_from_cam_b[:3, :3], int(est.inliers.sum())))
    return out


def pair_rotations(pairs: Sequence[PairPrediction]) -> list[RelativeRotation]:
    """The keypoints' relative rotations of the keypoint-posed pairs (a near-pure rotation's too)."""
    return [RelativeRotation(p.a, p.b, np.asarray(p.cam_a_from_cam_b, np.float64)[:3, :3],
                             int(p.evidence.inliers_keypoints)) for p in pairs if keypoint_posed(p)]


def average_rotations(world_from_cam: np.ndarray, relative: Sequence[RelativeRotation], from_tracks: int = 0,
                      seed: int = 0) -> AveragedRotations:
    """``world_from_cam [n, 4, 4]`` with each frame's rotation averaged from ``relative`` (module docstring); the
    last ``from_tracks`` of ``relative`` came from the tracks (reported)."""
    pycolmap = import_pycolmap()

    W = np.array(world_from_cam, np.float64)
    n = len(W)
    best: dict[tuple[int, int], RelativeRotation] = {}
    for r in relative:  # one edge per pair of frames: the one on more matches
        r = r if r.a < r.b else RelativeRotation(r.b, r.a, r.R.T, r.matches)
        if r.a != r.b and ((r.a, r.b) not in best or r.matches > best[(r.a, r.b)].matches):
            best[(r.a, r.b)] = r
    edges = list(best.values())
    out, done = W.copy(), np.zeros(n, bool)
    if edges:
        e = np.array([(r.a, r.b) for r in edges])
        labels = connected_components(sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)),
                                      directed=False)[1]
        for label in np.unique(labels):
            group = np.flatnonzero(labels == label)
            if len(group) < 3:
                continue
            rotations = _averaged(group, [r for r in edges if labels[r.a] == label], seed, pycolmap)
            if rotations is None:
                continue
            f0 = int(group[0])
            turn = W[f0, :3, :3] @ rotations[f0].T
            for i in group:
                out[i, :3, :3] = turn @ rotations[int(i)]
            done[group] = True
    change = max((geometry.rotation_error_deg(W[i, :3, :3], out[i, :3, :3]) for i in np.flatnonzero(done)), default=0.0)
    return AveragedRotations(out, len(edges), int(from_tracks), int(done.sum()), float(change))


def _averaged(group: np.ndarray, edges: Sequence[RelativeRotation], seed: int, pycolmap) -> dict | None:
    """``{frame: world_from_cam rotation}`` of one connected group by pycolmap's rotation averaging (the world is
    that solver's); None where it fails."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(camera_id=1, model="PINHOLE", width=2, height=2,
                                                    params=[1.0, 1.0, 1.0, 1.0]))
    for i in group:
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{int(i)}", camera_id=1, image_id=int(i) + 1),
                                         pycolmap.Rigid3d())
    graph = pycolmap.PoseGraph()
    for r in edges:
        b_from_a = np.eye(4)
        b_from_a[:3, :3] = r.R.T
        edge = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(b_from_a[:3, :4]))
        edge.num_matches = r.matches
        graph.add_edge(r.a + 1, r.b + 1, edge)
    options = pycolmap.RotationEstimatorOptions()
    options.random_seed = int(seed)
    if not pycolmap.run_rotation_averaging(options, graph, rec, []):
        return None
    out = {}
    for i in group:
        image = rec.images[int(i) + 1]
        if not image.has_pose:
            return None
        out[int(i)] = image.cam_from_world().rotation.matrix().T
    return out
