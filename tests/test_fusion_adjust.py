"""Pose chaining and the global adjustment of poses and track planes (exact recovery, drift removal, robustness)."""

import numpy as np
import pytest

from seqplanes import geometry
from seqplanes.fusion.adjust import adjust_poses_and_planes
from seqplanes.fusion.poses import chain_poses
from seqplanes.types import PairPrediction

# a room: floor, ceiling, four walls, a table top and one slanted panel (world frame, normals pointing out of
# the room, i.e. away from cameras inside it)
WORLD_N = np.array([[0, 0, -1.0], [0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, -1],
                    [0.6, 0.8, 0]])
WORLD_D = np.array([0.0, 2.6, 2.5, 2.5, 2.0, 2.0, -0.8, 2.4])


def trajectory(n):
    poses = []
    for i in range(n):
        a = 0.15 * i
        yaw = 0.5 * np.sin(a)
        R = geometry.so3_exp(np.array([0, 0, yaw])) @ np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
        poses.append(geometry.make_pose(R, [0.3 * np.cos(a), 0.3 * np.sin(a), 1.4]))
    return np.stack(poses)


def camera_planes(world_from_cam):
    T = geometry.invert(world_from_cam)
    return geometry.transform_plane_oriented(T, WORLD_N, WORLD_D)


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


def build(gt, noise_t=0.05, noise_deg=2.0, seed=0):
    """Observations of every plane in every frame, and noisy adjacent pair poses chained into initial poses."""
    rng = np.random.default_rng(seed)
    n = len(gt)
    obs, on, od = [], [], []
    for i in range(n):
        n_c, d_c = camera_planes(gt[i])
        for t in range(len(WORLD_N)):
            obs.append((i, t))
            on.append(n_c[t])
            od.append(d_c[t])
    pairs = []
    for i in range(n - 1):
        xi = np.concatenate([rng.normal(0, noise_t, 3), rng.normal(0, np.radians(noise_deg), 3)])
        pairs.append(pair(i, i + 1, geometry.relative_pose(gt[i], gt[i + 1]) @ geometry.se3_exp(xi)))
    chained = chain_poses(pairs, n)
    # initial track planes from frame 0 (world = camera 0)
    n0, d0 = camera_planes(gt[0])
    return np.array(obs), np.array(on), np.array(od), n0, d0, pairs, chained


def planes(observations, obs_normals, obs_offsets, obs_weights, track_normals, track_offsets):
    """The observation and track arguments of adjust_poses_and_planes (keyword-only) by name."""
    return dict(observations=observations, obs_normals=obs_normals, obs_offsets=obs_offsets,
                obs_weights=obs_weights, track_normals=track_normals, track_offsets=track_offsets)


def ate(est, gt):
    from seqplanes.eval.trajectory import compare_trajectories

    return compare_trajectories(est, gt)["ate"]


def test_exact_planes_remove_the_chaining_drift():
    gt = trajectory(12)
    obs, on, od, n0, d0, pairs, chained = build(gt)
    res = adjust_poses_and_planes(chained, **planes(obs, on, od, np.ones(len(obs)), n0, d0), pairs=(),
                                  max_nfev=100)
    gt0 = geometry.invert(gt[0]) @ gt
    before, after = ate(chained, gt), ate(res.world_from_cam, gt)
    assert before > 0.05
    np.testing.assert_allclose(res.world_from_cam, gt0, atol=1e-6)  # planes alone fix every pose exactly
    np.testing.assert_array_equal(res.world_from_cam[0], np.eye(4))
    assert after < 1e-6 and res.cost_after < 1e-12 < res.cost_before
    np.testing.assert_allclose(res.normals, n0, atol=1e-9)
    # with the (noisy) pair priors too the planes dominate
    res2 = adjust_poses_and_planes(chained, **planes(obs, on, od, np.ones(len(obs)), n0, d0), pairs=pairs)
    assert ate(res2.world_from_cam, gt) < 0.2 * before


def test_wrong_observation_is_down_weighted_by_the_robust_loss():
    gt = trajectory(10)
    obs, on, od, n0, d0, pairs, chained = build(gt, seed=1)
    bad = 4 * len(WORLD_N) + 2  # frame 4's wall 2 is reported 0.6 m off and tilted by 20 degrees
    on[bad] = geometry.so3_exp(np.array([0, np.radians(20), 0])) @ on[bad]
    od[bad] += 0.6
    res = adjust_poses_and_planes(chained, **planes(obs, on, od, np.ones(len(obs)), n0, d0), pairs=pairs)
    assert ate(res.world_from_cam, gt) < 0.02
    t4, r4 = geometry.pose_errors(res.world_from_cam[4], geometry.relative_pose(gt[0], gt[4]))
    assert t4 < 0.03 and r4 < 1.0


def test_frame_without_planes_follows_its_pair_priors():
    # frames 0-4 see the planes, frame 5 nothing; every pair pose is noisy except (4, 5): after the adjustment
    # frames 0-4 are exact (planes) and frame 5 is exact too, through its prior from frame 4
    gt = trajectory(6)
    obs, on, od, n0, d0, pairs, _ = build(gt, seed=2)
    pairs[4] = pair(4, 5, geometry.relative_pose(gt[4], gt[5]))
    chained = chain_poses(pairs, 6)
    keep = obs[:, 0] != 5
    res = adjust_poses_and_planes(chained, **planes(obs[keep], on[keep], od[keep], np.ones(keep.sum()), n0, d0),
                                  pairs=pairs,
                                  sigma_rel_translation=1.0, sigma_rel_rotation_deg=30.0)
    gt0 = geometry.invert(gt[0]) @ gt
    assert np.abs(chained[5] - gt0[5]).max() > 0.05
    np.testing.assert_allclose(res.world_from_cam, gt0, atol=1e-4)


def test_adjust_rejects_inconsistent_inputs():
    with pytest.raises(ValueError, match="outside"):
        adjust_poses_and_planes(np.tile(np.eye(4), (2, 1, 1)), **planes(np.array([[3, 0]]), np.zeros((1, 3)),
                                np.ones(1), np.ones(1), np.array([[0, 0, 1.0]]), np.ones(1)))
    with pytest.raises(ValueError, match="disagree"):
        adjust_poses_and_planes(np.tile(np.eye(4), (2, 1, 1)), **planes(np.array([[1, 0]]), np.zeros((2, 3)),
                                np.ones(1), np.ones(1), np.array([[0, 0, 1.0]]), np.ones(1)))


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


def _evidence(source, T):
    from seqplanes.types import PoseEvidence

    return PoseEvidence(source=source, reason="test", num_matches=100, inliers_keypoints=90, inliers_network=10,
                        parallax_px=4.0, scale_m=float(np.linalg.norm(T[:3, 3])), scale_source="depth",
                        scale_points=40)


def test_pair_sigmas_follow_each_pose_source():
    from dataclasses import replace

    from seqplanes.fusion.adjust import AdjustOptions

    T = geometry.make_pose(np.eye(3), [0.3, 0.0, 0.4])  # |t| = 0.5
    pairs = [replace(pair(0, 1, T), evidence=_evidence("keypoints", T)),
             replace(pair(1, 2, T), evidence=_evidence("keypoints-rotation", T)),
             replace(pair(2, 3, T), evidence=_evidence("network", T)), pair(3, 4, T)]
    o = AdjustOptions()
    sigma_t, sigma_r = o.pair_sigmas(pairs)
    np.testing.assert_allclose(sigma_t, [0.03 * 0.5 + 0.01, 0.1, 0.1, 0.1])  # keypoint-rotation: network translation
    np.testing.assert_allclose(sigma_r, [0.1, 0.1, 3.0, 3.0])
    np.testing.assert_allclose(o.offset_sigmas(np.array([1.0, 4.0])), [0.13, 0.43])
    assert o.pair_sigmas([])[0].shape == (0,)
    with pytest.raises(Exception, match="sigma_keypoint_rotation_deg"):
        AdjustOptions(sigma_keypoint_rotation_deg=0)


def test_keypoint_poses_are_not_bent_by_planes_with_a_scale_error_per_frame():
    """Exact keypoint poses and network-like planes (each frame's offsets off by its own factor, 0.8-1.25, normals
    1 degree off): weighted by source the adjustment keeps the poses; with the network's sigmas for every pair (the
    old behaviour) the planes bend them."""
    from dataclasses import replace

    from seqplanes.fusion.adjust import AdjustOptions

    gt = trajectory(10)
    obs, on, od, _, _, _, _ = build(gt, seed=3)
    rng = np.random.default_rng(3)
    scale = np.exp(rng.uniform(np.log(0.8), np.log(1.25), len(gt)))
    od = od * scale[obs[:, 0]]
    on = np.stack([geometry.so3_exp(rng.normal(0, np.radians(1.0), 3)) @ v for v in on])
    pairs = [replace(pair(i, i + 1, geometry.relative_pose(gt[i], gt[i + 1])),
                     evidence=_evidence("keypoints", geometry.relative_pose(gt[i], gt[i + 1]))) for i in range(9)]
    chained = chain_poses(pairs, 10)
    n0, d0 = geometry.transform_plane_oriented(chained[0], on[: len(WORLD_N)], od[: len(WORLD_N)])
    w = np.ones(len(obs))
    errors = {}
    for name, o in (("by source", AdjustOptions()),
                    ("uniform", AdjustOptions(sigma_offset_rel=0.0, sigma_keypoint_rotation_deg=3.0,
                                              sigma_keypoint_translation_rel=0.0, sigma_keypoint_translation_m=0.1))):
        sigma_t, sigma_r = o.pair_sigmas(pairs)
        res = adjust_poses_and_planes(chained, **planes(obs, on, od, w, n0, d0), pairs=pairs,
                                      sigma_offset=o.offset_sigmas(od), sigma_rel_translation=sigma_t,
                                      sigma_rel_rotation_deg=sigma_r)
        rel = [geometry.pose_errors(geometry.relative_pose(res.world_from_cam[i], res.world_from_cam[i + 1]),
                                    pairs[i].cam_a_from_cam_b)[1] for i in range(9)]
        errors[name] = (float(np.median(rel)), ate(res.world_from_cam, gt))
    assert errors["by source"][0] < 0.1 and errors["by source"][1] < 0.02
    assert errors["uniform"][0] > 3 * errors["by source"][0] and errors["uniform"][1] > 0.05
