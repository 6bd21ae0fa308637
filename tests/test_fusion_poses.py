"""Pose chaining (adjacent pairs, keypoint bridges around network-posed pairs) and oriented plane transforms."""

import numpy as np
import pytest

from seqplanes import geometry
from seqplanes.fusion.poses import chain_poses
from seqplanes.types import PairPrediction


def trajectory(n):
    poses = []
    for i in range(n):
        a = 0.15 * i
        yaw = 0.5 * np.sin(a)
        R = geometry.so3_exp(np.array([0, 0, yaw])) @ np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
        poses.append(geometry.make_pose(R, [0.3 * np.cos(a), 0.3 * np.sin(a), 1.4]))
    return np.stack(poses)


def pair(a, b, T):
    return PairPrediction(a, b, T, np.zeros((0, 2), np.int64), np.zeros(0))


def test_chain_poses_composes_adjacent_pairs():
    gt = trajectory(6)
    rel = [pair(i, i + 1, geometry.relative_pose(gt[i], gt[i + 1])) for i in range(5)]
    chained = chain_poses(rel[::-1] + [pair(0, 2, np.eye(4))], 6)  # order and extra edges do not matter
    np.testing.assert_allclose(chained, geometry.invert(gt[0]) @ gt, atol=1e-12)
    assert chain_poses([], 1).shape == (1, 4, 4)
    with pytest.raises(ValueError, match=r"frame 3 is connected to frame 0 by no pair.*adjacent pair \(2, 3\)"):
        chain_poses(rel[:2] + rel[3:], 6)


def test_transform_plane_oriented_batched_keeps_orientation_and_points():
    rng = np.random.default_rng(5)
    poses = np.stack([geometry.make_pose(geometry.so3_exp(rng.normal(size=3)), rng.normal(size=3) * 3)
                      for _ in range(6)])
    n = rng.normal(size=(6, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = rng.uniform(-2, 2, 6)
    n_a, d_a = geometry.transform_plane_oriented(poses, n, d)  # one pose per plane
    for i in range(6):
        ni, di = geometry.transform_plane_oriented(poses[i], n[i], d[i])
        np.testing.assert_allclose(n_a[i], ni, atol=1e-12)
        assert d_a[i] == pytest.approx(di, abs=1e-12)
        np.testing.assert_allclose(ni, poses[i][:3, :3] @ n[i], atol=1e-12)  # orientation kept, d may be < 0
        X = rng.normal(size=(4, 3))
        X -= (X @ n[i] - d[i])[:, None] * n[i]  # points on the plane in frame b
        np.testing.assert_allclose(geometry.transform_points(poses[i], X) @ ni, di, atol=1e-9)
        # transform_plane is the same plane with d >= 0
        nf, df = geometry.transform_plane(poses[i], n[i], d[i])
        assert df >= 0 and np.allclose(np.sign(di) * ni, nf) and df == pytest.approx(abs(di))


def _verified(a, b, T, source):
    from seqplanes.types import PoseEvidence

    ev = PoseEvidence(source, "", 100, 80 if source != "network" else 0, 10, 5.0, 1.0, "depth", 50)
    return PairPrediction(a, b, T, np.zeros((0, 2), np.int64), np.zeros(0), ev)


def test_chain_poses_goes_around_network_posed_pairs_through_keypoint_bridges():
    gt = trajectory(6)
    rel = [geometry.relative_pose(gt[i], gt[i + 1]) for i in range(5)]
    wrong = geometry.se3_exp(np.array([0.1, 0, 0, 0, np.radians(10), 0]))  # a network pose 10 deg off
    exact = geometry.invert(gt[0]) @ gt

    def chained(pairs):
        return chain_poses(pairs, 6)

    # (2, 3) is the network's (wrong); the keypoint bridge (1, 3) carries frame 3 and every later frame
    adjacent = [_verified(i, i + 1, rel[i] @ wrong if i == 2 else rel[i], "network" if i == 2 else "keypoints")
                for i in range(5)]
    bridge = _verified(1, 3, geometry.relative_pose(gt[1], gt[3]), "keypoints")
    np.testing.assert_allclose(chained(adjacent + [bridge]), exact, atol=1e-9)
    assert np.abs(chained(adjacent)[3:] - exact[3:]).max() > 0.05  # without the bridge frame 3 on is off
    # walked backwards: (0, 1) is the network's, frame 1 comes from the bridge (0, 2) and the pair (1, 2)
    adjacent = [_verified(i, i + 1, rel[i] @ wrong if i == 0 else rel[i], "network" if i == 0 else "keypoints-rotation")
                for i in range(5)]
    bridge = _verified(0, 2, geometry.relative_pose(gt[0], gt[2]), "keypoints")
    np.testing.assert_allclose(chained(adjacent + [bridge]), exact, atol=1e-9)
    # with every adjacent pair verified a bridge is not taken, and a network-posed bridge never is
    adjacent = [_verified(i, i + 1, rel[i], "keypoints") for i in range(5)]
    off = _verified(1, 3, geometry.relative_pose(gt[1], gt[3]) @ wrong, "keypoints")
    np.testing.assert_allclose(chained(adjacent + [off]), exact, atol=1e-9)
    adjacent[2] = _verified(2, 3, rel[2] @ wrong, "network")
    with_network_bridge = chained(adjacent + [_verified(1, 3, geometry.relative_pose(gt[1], gt[3]), "network")])
    np.testing.assert_allclose(with_network_bridge, chained(adjacent), atol=1e-12)


