"""View overlap (geometry.pair_overlap) against closed forms, and the trajectory modes' overlap targets."""

import math

import numpy as np
import pytest

from seqplanes.geometry import (
    covisible_fraction,
    intrinsics_from_fov,
    make_pose,
    pair_overlap,
    relative_pose,
    rotation_angle,
)
from seqplanes.synth.render import RoomRenderer
from seqplanes.synth.scenes import make_room
from seqplanes.synth.trajectories import camera_pose, make_trajectory
from seqplanes.synth.writer import render_sequence, sequence_rngs, texel_for

W, H = 128, 96


def test_overlap_of_a_view_with_itself_is_one():
    d = np.random.default_rng(0).uniform(1, 4, (H, W))
    K = intrinsics_from_fov(60, W, H)
    assert pair_overlap(d, d, K, np.eye(4)) == 1.0


@pytest.mark.parametrize("shift", [0.1, 0.5, 1.0])
def test_overlap_of_a_sideways_step_before_a_wall(shift):
    """Fronto-parallel wall at z = 2: a sideways step t moves the image by fx t / z pixels, so the shared share
    is 1 - fx t / (z W) in both directions."""
    K = intrinsics_from_fov(60, W, H)
    d = np.full((H, W), 2.0)
    a_from_b = make_pose(np.eye(3), [shift, 0.0, 0.0])
    expected = 1 - K[0, 0] * shift / (2.0 * W)
    assert abs(pair_overlap(d, d, K, a_from_b) - expected) <= 1.0 / W + 1e-9
    assert abs(covisible_fraction(d, d, K, a_from_b) - expected) <= 1.0 / W + 1e-9


def test_overlap_depth_test_and_disjoint_views():
    K = intrinsics_from_fov(60, W, H)
    d = np.full((H, W), 2.0)
    assert pair_overlap(d, d + 0.2, K, np.eye(4)) == 0.0  # something 20 cm nearer hides the surface
    assert pair_overlap(d, d + 0.04, K, np.eye(4)) == 1.0  # within the 5 cm test
    turned = make_pose(np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]]), [0, 0, 0])  # looks backwards
    assert pair_overlap(d, d, K, turned) == 0.0
    with pytest.raises(ValueError):
        covisible_fraction(d[None], d, K, np.eye(4))


def test_camera_pose_convention():
    T = camera_pose(np.array([1.0, 2.0, 1.5]), yaw=0.0, pitch=0.0)
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)  # optical axis along world +x
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # image down = world down
    np.testing.assert_allclose(T[:3, 0], [0, -1, 0], atol=1e-12)
    assert abs(np.linalg.det(T[:3, :3]) - 1) < 1e-12


def _trajectory_overlaps(mode, n_seq, n_frames, seed):
    ovs, rots, rooms_poses = [], [], []
    for i in range(n_seq):
        room_seed, rng, _ = sequence_rngs(seed, i)
        room = make_room(room_seed)
        K = intrinsics_from_fov(float(rng.uniform(55, 75)), W, H)
        r = RoomRenderer(room, texel=texel_for(K))
        poses = make_trajectory(mode, room, r, K, W, H, n_frames, rng)
        depths = [r.probe(T, K, W, H)[0] for T in poses]
        for a in range(n_frames - 1):
            rel = relative_pose(poses[a], poses[a + 1])
            ovs.append(pair_overlap(depths[a], depths[a + 1], K, rel))
            rots.append(math.degrees(float(rotation_angle(rel[:3, :3]))))
        rooms_poses.append((room, poses))
    return np.array(ovs), np.array(rots), rooms_poses


def test_video_mode_overlap_and_smoothness():
    ovs, rots, rooms_poses = _trajectory_overlaps("video", 3, 8, seed=2)
    assert ovs.min() >= 0.70, ovs
    assert rots.max() < 6.0
    for room, poses in rooms_poses:
        c = poses[:, :3, 3]
        assert room.free(c).all()
        assert (c[:, 2] >= 1.0).all() and (c[:, 2] <= 2.0).all()
        assert np.linalg.norm(np.diff(c, axis=0), axis=1).max() < 0.25


def test_pan_mode_is_a_slow_hand_held_pan():
    """The slow pan (a person filming a room slowly, ``TrajectoryTargets.pan_pace``): about 1 cm and half a degree
    between frames, a smooth path through free space, the video path's walk slowed down."""
    ovs, rots, rooms_poses = _trajectory_overlaps("pan", 3, 12, seed=2)
    steps = np.concatenate([np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) for _, poses in rooms_poses])
    assert ovs.min() >= 0.9
    assert 0.004 <= np.median(steps) <= 0.016 and steps.max() < 0.025, steps
    assert rots.max() < 1.0 and np.median(rots) > 0.05, rots
    for room, poses in rooms_poses:
        assert room.free(poses[:, :3, 3]).all()


@pytest.mark.slow
def test_sparse_mode_overlap_statistics_over_200_pairs():
    ovs, rots, rooms_poses = _trajectory_overlaps("sparse", 20, 11, seed=7)
    assert len(ovs) >= 200
    assert ovs.min() >= 0.10 and ovs.max() <= 0.50, (ovs.min(), ovs.max())
    assert 0.20 <= ovs.mean() <= 0.30, ovs.mean()
    assert rots.max() <= 60.0
    assert rots.mean() > 20.0  # wide baselines, not just small turns
    for room, poses in rooms_poses:
        c = poses[:, :3, 3]
        assert room.free(c).all() and (c[:, 2] >= 1.0).all() and (c[:, 2] <= 2.0).all()


def test_probe_depth_is_the_rendered_depth():
    """The trajectory search measures overlap on depth-only probes; they equal the full renders' depth."""
    seq = render_sequence(seed=3, index=0, n_frames=2, mode="sparse", size=(W, H))
    r = RoomRenderer(seq.room, texel=0.05)
    for f in seq.frames:
        d, _ = r.probe(f.world_from_cam, seq.K, W, H)
        np.testing.assert_array_equal(d, f.depth)
    assert 0.10 <= seq.overlaps[0] <= 0.50


def test_covisible_fraction_matches_the_direct_computation():
    """The separable fast path equals back-project / transform / project / nearest-pixel depth test."""
    from seqplanes.geometry import depth_to_points, project_points, so3_exp, transform_points

    rng = np.random.default_rng(5)
    K = intrinsics_from_fov(65, W, H)
    for _ in range(5):
        src = 2.0 + rng.uniform(0, 0.08, (H, W))
        src[rng.random((H, W)) < 0.1] = 0.0  # some invalid pixels
        dst = 2.0 + rng.uniform(0, 0.08, (H, W))
        T = make_pose(so3_exp(rng.normal(0, 0.05, 3)), [*rng.normal(0, 0.3, 2), 0.0])
        uv, z = project_points(K, transform_points(T, depth_to_points(src, K)))
        valid = src > 0
        ins = valid & (z > 1e-6) & (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)
        seen = dst[np.floor(uv[ins][:, 1]).astype(int), np.floor(uv[ins][:, 0]).astype(int)]
        expected = np.count_nonzero(np.abs(seen - z[ins]) < 0.05) / valid.sum()
        assert 0.02 < expected < 0.98
        assert abs(covisible_fraction(src, dst, K, T) - expected) < 1e-12
