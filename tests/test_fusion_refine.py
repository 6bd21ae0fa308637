"""Plane-based pair refinement: Kabsch rotation, exact recovery from planes, robustness, and its refusals."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from seqplanes import geometry
from seqplanes.fusion.refine import normal_spread, plane_residuals, refine_pair_pose
from seqplanes.types import FramePlanes, PairPrediction


def random_rotation(rng, max_angle=np.pi):
    axis = rng.normal(size=3)
    return geometry.so3_exp(axis / np.linalg.norm(axis) * rng.uniform(0, max_angle))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_kabsch_rotation_recovers_a_random_rotation(seed):
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    src = rng.normal(size=(6, 3))
    src /= np.linalg.norm(src, axis=1, keepdims=True)
    np.testing.assert_allclose(geometry.kabsch_rotation(src, src @ R.T), R, atol=1e-9)
    # a grossly wrong direction with ~zero weight does not matter
    dst = src @ R.T
    dst[0] = -dst[0]
    w = np.array([1e-12, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(geometry.kabsch_rotation(src, dst, w), R, atol=1e-6)
    with pytest.raises(ValueError):
        geometry.kabsch_rotation(src, dst[:3])


def frame(normals, offsets, areas=None):
    P = len(offsets)
    areas = np.full(P, 500) if areas is None else np.asarray(areas)
    return FramePlanes(
        segmentation=np.full((4, 4), -1, dtype=np.int32), normals=np.asarray(normals, float),
        offsets=np.asarray(offsets, float), scores=np.ones(P), depth=np.zeros((4, 4), np.float32), K=np.eye(3),
        query_index=np.arange(P), areas=areas,
    )


def scene_pair(normals_b, offsets_b, T_ab):
    """Planes of frame b and the same planes seen from frame a (``T_ab = cam_a_from_cam_b``)."""
    n_a, d_a = geometry.transform_plane(T_ab, np.asarray(normals_b, float), np.asarray(offsets_b, float))
    return frame(n_a, d_a), frame(normals_b, offsets_b)


ROOM_NORMALS = np.array([[0, 1.0, 0], [1, 0, 0], [0, 0, 1], [-1, 0, 0], [0.6, 0, 0.8]])
ROOM_OFFSETS = np.array([1.5, 2.0, 3.0, 1.8, 2.5])


def test_refinement_recovers_the_exact_pose_from_planes():
    rng = np.random.default_rng(1)
    T_gt = geometry.make_pose(random_rotation(rng, 0.5), [0.3, -0.1, 0.4])
    fa, fb = scene_pair(ROOM_NORMALS, ROOM_OFFSETS, T_gt)
    noisy = T_gt @ geometry.se3_exp(np.array([0.05, -0.04, 0.03, 0.02, -0.03, 0.01]))
    pair = PairPrediction(0, 1, noisy, np.stack([np.arange(5)] * 2, 1), np.ones(5))
    r = refine_pair_pose(pair, fa, fb)
    assert r.accepted and r.reason == "accepted" and r.num_inliers == 5
    t_err, r_err = geometry.pose_errors(r.cam_a_from_cam_b, T_gt)
    assert t_err < 1e-9 and r_err < 1e-7
    assert r.residual_after < 1e-12 < r.residual_before


def test_refinement_is_robust_to_a_wrong_match():
    rng = np.random.default_rng(2)
    T_gt = geometry.make_pose(random_rotation(rng, 0.4), [0.2, 0.1, -0.3])
    normals = np.vstack([ROOM_NORMALS, [[0, -0.6, 0.8]]])
    offsets = np.append(ROOM_OFFSETS, 2.2)
    fa, fb = scene_pair(normals, offsets, T_gt)
    matches = np.stack([np.arange(6)] * 2, 1)
    matches[5, 1] = 0  # plane 5 of a matched to plane 0 (the floor) of b
    noisy = T_gt @ geometry.se3_exp(np.array([0.03, 0.0, -0.02, 0.01, 0.02, -0.02]))
    r = refine_pair_pose(PairPrediction(0, 1, noisy, matches, np.ones(6)), fa, fb)
    assert r.accepted and r.num_inliers == 5
    t_err, r_err = geometry.pose_errors(r.cam_a_from_cam_b, T_gt)
    assert t_err < 1e-9 and r_err < 1e-7


def test_refinement_refuses_degenerate_few_and_exact_cases():
    rng = np.random.default_rng(3)
    T_gt = geometry.make_pose(random_rotation(rng, 0.3), [0.2, 0.0, 0.1])
    noisy = T_gt @ geometry.se3_exp(np.array([0.05, 0, 0, 0, 0.03, 0]))
    # three walls around a vertical axis: their normals span only the horizontal plane
    walls = np.array([[1.0, 0, 0], [0, 0, 1], [-0.6, 0, 0.8], [0.8, 0, -0.6]])
    fa, fb = scene_pair(walls, [2.0, 3.0, 2.5, 1.0], T_gt)
    r = refine_pair_pose(PairPrediction(0, 1, noisy, np.stack([np.arange(4)] * 2, 1), np.ones(4)), fa, fb)
    assert not r.accepted and r.reason == "degenerate normals"
    np.testing.assert_array_equal(r.cam_a_from_cam_b, noisy)

    fa, fb = scene_pair(ROOM_NORMALS[:2], ROOM_OFFSETS[:2], T_gt)
    r = refine_pair_pose(PairPrediction(0, 1, noisy, np.array([[0, 0], [1, 1]]), np.ones(2)), fa, fb)
    assert not r.accepted and r.reason == "few matches"

    # the regressed pose is already exact: nothing to improve, pose returned unchanged
    fa, fb = scene_pair(ROOM_NORMALS, ROOM_OFFSETS, T_gt)
    r = refine_pair_pose(PairPrediction(0, 1, T_gt, np.stack([np.arange(5)] * 2, 1), np.ones(5)), fa, fb)
    assert not r.accepted and r.reason == "no improvement"
    np.testing.assert_array_equal(r.cam_a_from_cam_b, T_gt)


def test_fragile_fit_may_not_move_the_pose_far():
    # floor, one wall, one other wall: each direction rests on one match; a wrong match on the x-wall (to a
    # parallel wall 1.9 m away) fits perfectly and would move the pose 1.9 m: refused
    T_gt = geometry.make_pose(np.eye(3), [0.1, 0.0, 0.2])
    normals_b = np.array([[0, 1.0, 0], [1.0, 0, 0], [0, 0, 1.0], [1.0, 0, 0]])
    offsets_b = np.array([1.5, 2.0, 3.0, 3.9])
    fa, fb = scene_pair(normals_b, offsets_b, T_gt)
    matches = np.array([[0, 0], [1, 3], [2, 2]])  # x-wall 1 of a matched to the far x-wall 3 of b
    noisy = T_gt @ geometry.se3_exp(np.array([0.02, 0.01, 0.0, 0.0, 0.01, 0.0]))
    r = refine_pair_pose(PairPrediction(0, 1, noisy, matches, np.ones(3)), fa, fb)
    assert not r.accepted and r.reason == "fragile and far"
    # the same fragile configuration with the right match is a small move: accepted, exact
    r = refine_pair_pose(PairPrediction(0, 1, noisy, np.array([[0, 0], [1, 1], [2, 2]]), np.ones(3)), fa, fb)
    assert r.accepted and geometry.pose_errors(r.cam_a_from_cam_b, T_gt)[0] < 1e-9


def test_plane_residuals_and_spread():
    fa, fb = scene_pair(ROOM_NORMALS, ROOM_OFFSETS, np.eye(4))
    r2 = plane_residuals(np.eye(4), fa.normals, fa.offsets, fb.normals, fb.offsets)
    np.testing.assert_allclose(r2, 0, atol=1e-20)
    shifted = geometry.make_pose(np.eye(3), [0.05, 0, 0])  # 1 sigma of offset along x
    r2 = plane_residuals(shifted, fa.normals, fa.offsets, fb.normals, fb.offsets, sigma_offset=0.05)
    np.testing.assert_allclose(r2, (ROOM_NORMALS[:, 0]) ** 2, atol=1e-12)
    assert normal_spread(np.eye(3), np.ones(3)) == pytest.approx(1 / 3)
    assert normal_spread(np.array([[1.0, 0, 0], [0, 1, 0]]), np.ones(2)) == pytest.approx(0, abs=1e-12)
