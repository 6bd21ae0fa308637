"""Rotation averaging for the bundle adjustment's start (fusion/rotations.py): exact synthetic poses and tracks."""

from __future__ import annotations

import numpy as np
from test_fusion_bundle import H, K, W, _rot

from seqplanes import geometry as g
from seqplanes.fusion.rotations import RelativeRotation, average_rotations, span_rotations


def _pan(n: int) -> np.ndarray:
    """``world_from_cam [n, 4, 4]``: a slow pan, 0.4 deg and about 1 cm per frame."""
    return np.array([g.make_pose(_rot(0.4 * i) @ _rot(0.2 * np.sin(0.3 * i), (1, 0, 0)),
                                 np.array([0.01 * i, 0.002 * np.sin(i), 0.004 * i])) for i in range(n)])


def _relative(gt, a, b, bias_deg=0.0, matches=100):
    R = g.relative_pose(gt[a], gt[b])[:3, :3]
    return RelativeRotation(a, b, _rot(bias_deg, (0, 1, 0.3)) @ R, matches)


def _max_error_deg(est, gt) -> float:
    """The largest rotation error of a frame, both trajectories relative to their frame 0."""
    return max(float(g.rotation_error_deg(g.relative_pose(est[0], est[i])[:3, :3],
                                          g.relative_pose(gt[0], gt[i])[:3, :3])) for i in range(len(gt)))


def test_long_span_rotations_take_the_drift_out_of_biased_adjacent_ones():
    """Every adjacent rotation 0.2 deg off in the same sense (a near-pure rotation absorbing its translation): the
    chain drifts 5.8 deg over 30 frames. With the exact rotations of the frames 4 and 8 apart averaged in, every frame
    is within 0.3 deg (the biased ones still pull, most near the ends, where fewer spans reach); the camera centres
    are the chain's, and frame 0 stays where it was."""
    n = 30
    gt = _pan(n)
    adjacent = [_relative(gt, a, a + 1, bias_deg=0.2) for a in range(n - 1)]
    chain = [np.eye(4)]
    for r in adjacent:
        chain.append(chain[-1] @ g.make_pose(r.R, np.zeros(3)))
    chain = np.array(chain)
    chain[:, :3, 3] = gt[:, :3, 3] - gt[0, :3, 3]
    assert _max_error_deg(chain, gt) > 5.0
    spans = [_relative(gt, a, a + s) for s in (4, 8) for a in range(n - s)]
    out = average_rotations(chain, [*adjacent, *spans], from_tracks=len(spans))
    assert _max_error_deg(out.world_from_cam, gt) < 0.3
    assert np.allclose(out.world_from_cam[:, :3, 3], chain[:, :3, 3])
    assert np.allclose(out.world_from_cam[0], chain[0], atol=1e-9)
    assert out.frames == n and out.relative == len(adjacent) + len(spans) and out.from_tracks == len(spans)
    assert out.change_deg > 5.0
    alone = average_rotations(chain, adjacent)  # adjacent rotations alone: nothing to correct them with
    assert _max_error_deg(alone.world_from_cam, gt) > 5.0


def test_each_group_is_averaged_alone_and_frames_in_no_group_keep_their_rotation():
    """Frames 0-5 and 7-11 joined by relative rotations, frame 6 by none (the network posed its pairs): each group
    is turned to where the chain has its first frame, frame 6 keeps the chain's rotation, and a group of two
    frames (12, 13) is left as it is."""
    n = 14
    gt = _pan(n)
    chain = np.array([g.make_pose(_rot(1.0 * i, (1, 0, 0)) @ gt[i, :3, :3], gt[i, :3, 3]) for i in range(n)])
    relative = [_relative(gt, a, a + 1) for a in (*range(5), *range(7, 11), 12)]
    relative += [_relative(gt, a, a + 2) for a in (*range(4), *range(7, 10))]
    out = average_rotations(chain, relative)
    for group in (range(0, 6), range(7, 12)):
        f0 = group[0]
        for i in group:
            want = chain[f0, :3, :3] @ g.relative_pose(gt[f0], gt[i])[:3, :3]
            assert g.rotation_error_deg(out.world_from_cam[i, :3, :3], want) < 1e-6, i
    for i in (6, 12, 13):
        assert np.allclose(out.world_from_cam[i], chain[i])
    assert out.frames == 11


def test_span_rotations_pose_frames_apart_on_their_common_track_points():
    """Exact tracks of 400 points seen by a slow pan: the frames 4 and 8 apart are posed to 0.01 deg; frames with
    fewer common points than ``min_points`` are not posed."""
    rng = np.random.default_rng(3)
    n = 14
    gt = _pan(n)
    X = np.column_stack([rng.uniform(-2, 2, 400), rng.uniform(-1.2, 1.2, 400), rng.uniform(2.0, 4.0, 400)])
    frame, point, xy = [], [], []
    for i in range(n):
        uv, z = g.project_points(K, g.transform_points(g.invert(gt[i]), X))
        ok = (z > 0.1) & (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H)
        ok &= (np.arange(len(X)) % n != i) | (i < 4)  # each point missed by one frame
        frame += [i] * int(ok.sum())
        point += np.flatnonzero(ok).tolist()
        xy.append(uv[ok])
    frame, point, xy = np.array(frame), np.array(point), np.concatenate(xy)
    out = span_rotations(frame, point, xy, K, n, spans=(4, 8))
    assert sorted((r.a, r.b) for r in out) == sorted((a, a + s) for s in (4, 8) for a in range(n - s))
    for r in out:
        assert g.rotation_error_deg(r.R, g.relative_pose(gt[r.a], gt[r.b])[:3, :3]) < 0.01
        assert r.matches >= 250
    few = span_rotations(frame, point, xy, K, n, spans=(4,), min_points=401)
    assert few == []
