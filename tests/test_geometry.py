"""Property tests of seqplanes.geometry: round trips on random poses, planes and depths (numpy and torch)."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from seqplanes import geometry as g

seeds = st.integers(min_value=0, max_value=2**31 - 1)


def random_pose(rng: np.random.Generator, max_angle: float = math.pi) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0, max_angle)
    return g.make_pose(g.so3_exp(axis * angle), rng.normal(size=3) * 2.0)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_compose_invert_round_trip(seed):
    rng = np.random.default_rng(seed)
    T = random_pose(rng)
    np.testing.assert_allclose(g.compose(T, g.invert(T)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(g.invert(g.invert(T)), T, atol=1e-12)
    X = rng.normal(size=(5, 3))
    np.testing.assert_allclose(g.transform_points(g.invert(T), g.transform_points(T, X)), X, atol=1e-12)
    A, B = random_pose(rng), random_pose(rng)
    np.testing.assert_allclose(g.relative_pose(A, B), np.linalg.inv(A) @ B, atol=1e-10)


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_quaternion_matches_scipy_and_round_trips(seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    R = g.quat_to_matrix(q)
    np.testing.assert_allclose(R, Rotation.from_quat(q / np.linalg.norm(q)).as_matrix(), atol=1e-12)
    q2 = g.matrix_to_quat(R)
    assert q2[3] >= 0
    np.testing.assert_allclose(q2, g.canonical_quaternion(q), atol=1e-10)
    Rt = g.quat_to_matrix_torch(torch.tensor(q, dtype=torch.float64))
    np.testing.assert_allclose(Rt.numpy(), R, atol=1e-12)
    np.testing.assert_allclose(g.matrix_to_quat_torch(Rt).numpy(), q2, atol=1e-10)


def test_quaternion_near_pi_and_identity():
    for R in [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]:
        np.testing.assert_allclose(g.quat_to_matrix(g.matrix_to_quat(R)), R, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(seeds, st.sampled_from([1e-9, 1e-4, 0.5, 2.0, math.pi - 1e-6, math.pi]))
def test_se3_log_exp_round_trip(seed, angle):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = g.make_pose(g.so3_exp(axis * angle), rng.normal(size=3))
    xi = g.se3_log(T)
    assert abs(np.linalg.norm(xi[3:]) - angle) < 1e-6
    np.testing.assert_allclose(g.se3_exp(xi), T, atol=1e-8)
    # torch (float64) agrees with numpy
    Tt = torch.tensor(T)
    xit = g.se3_log_torch(Tt)
    if angle < math.pi - 1e-3:
        np.testing.assert_allclose(xit.numpy(), xi, atol=1e-7)
    np.testing.assert_allclose(g.se3_exp_torch(xit).numpy(), T, atol=1e-6)


@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.3, math.pi / 2, math.pi - 1e-5, math.pi])
def test_so3_log_torch_gradient_finite(angle):
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    axis = axis / axis.norm()
    R = g.so3_exp_torch(axis * angle).clone().requires_grad_(True)
    w = g.so3_log_torch(R)
    assert torch.allclose(w.norm(), torch.tensor(angle, dtype=torch.float64), atol=1e-5)
    w.norm().add(w.sum()).backward()
    assert torch.isfinite(R.grad).all()


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_transform_plane_keeps_points_on_plane(seed):
    rng = np.random.default_rng(seed)
    a_from_b = random_pose(rng)
    n_b = rng.normal(size=3)
    n_b /= np.linalg.norm(n_b)
    d_b = rng.uniform(0.2, 5.0)
    # points on the plane in frame b
    basis = np.linalg.svd(n_b[None])[2][1:]
    X_b = n_b * d_b + rng.normal(size=(6, 2)) @ basis
    n_a, d_a = g.transform_plane(a_from_b, n_b, d_b)
    assert d_a >= 0 and abs(np.linalg.norm(n_a) - 1) < 1e-12
    X_a = g.transform_points(a_from_b, X_b)
    np.testing.assert_allclose(X_a @ n_a, d_a, atol=1e-9)
    # and back
    n_bb, d_bb = g.transform_plane(g.invert(a_from_b), n_a, d_a)
    np.testing.assert_allclose(np.abs(n_bb @ n_b), 1.0, atol=1e-12)
    np.testing.assert_allclose(X_b @ n_bb, d_bb, atol=1e-9)


def test_planar_depth_matches_ray_plane_intersection():
    K = g.intrinsics_from_fov(60.0, 64, 48)
    n = np.array([0.1, -0.2, 0.97])
    n /= np.linalg.norm(n)
    d = 2.5
    p = g.plane_to_param(n, d)
    z = g.planar_depth(p, K, 48, 64)
    X = g.depth_to_points(z, K)
    np.testing.assert_allclose(X @ n, d, atol=1e-9)
    zt = g.planar_depth_torch(torch.tensor(p)[None, None], torch.tensor(K)[None], 48, 64)[0, 0]
    np.testing.assert_allclose(zt.numpy(), z, atol=1e-9)
    # pixel-centre convention: pixel (0, 0) looks along ((0.5 - cx) / fx, (0.5 - cy) / fy, 1)
    ray = g.pixel_rays(K, 48, 64)[0, 0]
    np.testing.assert_allclose(ray, [(0.5 - K[0, 2]) / K[0, 0], (0.5 - K[1, 2]) / K[1, 1], 1.0])
    n2, d2 = g.param_to_plane(p)
    np.testing.assert_allclose(n2, n)
    assert abs(d2 - d) < 1e-12
    # a plane behind the camera gives 0 (undefined), never a negative depth
    assert (g.planar_depth(-p, K, 48, 64) == 0).all()


def test_plane_depth_along_rays_one_plane_and_one_per_ray():
    K = g.intrinsics_from_fov(60.0, 64, 48)
    n = np.array([0.1, -0.2, 0.97])
    n /= np.linalg.norm(n)
    xy = np.array([[3.5, 7.5], [40.0, 20.0], [63.5, 47.5]])
    rays = g.rays_through(K, xy)
    z = g.plane_depth_along_rays(rays, n, 2.5)
    np.testing.assert_allclose((rays * z[:, None]) @ n, 2.5, atol=1e-12)
    # the same as the dense planar depth at those pixel centres
    dense = g.planar_depth(g.plane_to_param(n, 2.5), K, 48, 64)
    np.testing.assert_allclose(z[0], dense[7, 3], atol=1e-12)
    # one plane per ray; a plane behind the camera and one parallel to its ray give inf, never a negative depth
    normals = np.stack([n, -n, [1.0, 0.0, 0.0]])
    rays_par = rays.copy()
    rays_par[2] = [0.0, 0.5, 1.0]
    z2 = g.plane_depth_along_rays(rays_par, normals, np.array([2.5, 2.5, 1.0]))
    assert np.isfinite(z2[0]) and np.isinf(z2[1]) and np.isinf(z2[2])


@settings(max_examples=40, deadline=None)
@given(seeds, st.booleans())
def test_umeyama_recovers_similarity(seed, with_noise):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(20, 3))
    s_true = rng.uniform(0.2, 5.0)
    T = random_pose(rng)
    dst = s_true * src @ T[:3, :3].T + T[:3, 3]
    if with_noise:
        dst += rng.normal(scale=1e-4, size=dst.shape)
    s, R, t = g.umeyama_sim3(src, dst)
    tol = 1e-3 if with_noise else 1e-9
    assert abs(s - s_true) < tol * s_true * 10
    np.testing.assert_allclose(R, T[:3, :3], atol=tol * 10)
    moved = g.apply_sim3_to_poses(s, R, t, np.eye(4)[None])
    np.testing.assert_allclose(moved[0, :3, 3], t)
    est = np.stack([g.make_pose(np.eye(3), c) for c in src])
    gt = g.apply_sim3_to_poses(s_true, T[:3, :3], T[:3, 3], est)
    aligned = g.apply_sim3_to_poses(*g.align_sim3_poses(est, gt), est)
    assert np.abs(aligned[:, :3, 3] - gt[:, :3, 3]).max() < (1e-3 if with_noise else 1e-9)


def test_umeyama_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 3"):
        g.umeyama_sim3(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="equal shape"):
        g.umeyama_sim3(np.zeros((4, 3)), np.zeros((5, 3)))


def test_scale_intrinsics_keeps_pixel_centres():
    K = g.intrinsics_from_fov(70.0, 640, 480)
    K2 = g.scale_intrinsics(K, 0.5, 0.5)
    # the same 3D ray hits the same relative image position: corner pixel edges map to edges
    ray = np.linalg.inv(K) @ np.array([640.0, 480.0, 1.0])
    np.testing.assert_allclose(K2 @ ray, [320.0, 240.0, 1.0])


def test_rotation_angle_and_pose_errors():
    R = g.so3_exp(np.array([0.0, 0.0, math.radians(10.0)]))
    T = g.make_pose(R, [1.0, 0, 0])
    t_err, r_err = g.pose_errors(T, np.eye(4))
    assert abs(t_err - 1.0) < 1e-12 and abs(r_err - 10.0) < 1e-9
    assert abs(float(g.rotation_angle(g.so3_exp(np.array([1e-9, 0, 0])))) - 1e-9) < 1e-15


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_rotation_error_deg_is_the_geodesic_angle_of_the_difference(seed):
    rng = np.random.default_rng(seed)
    R_gt = random_pose(rng)[:3, :3]
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(0.0, math.pi * 0.99)
    R_pred = R_gt @ g.so3_exp(axis * angle)
    assert abs(float(g.rotation_error_deg(R_pred, R_gt)) - math.degrees(angle)) < 1e-6
    batch = g.rotation_error_deg(np.stack([R_pred, R_gt]), np.stack([R_gt, R_gt]))  # [..., 3, 3] broadcast
    np.testing.assert_allclose(batch, [math.degrees(angle), 0.0], atol=1e-6)


def test_translation_angle_error_deg_is_scale_free_and_nan_when_undefined():
    """One translation-direction error for the benchmark, the trajectory comparison and the bench scripts."""
    t = np.array([1.0, 0.0, 0.0])
    assert float(g.translation_angle_error_deg(5.0 * t, t)) == 0.0
    assert abs(float(g.translation_angle_error_deg([0.0, 2.0, 0.0], t)) - 90.0) < 1e-12
    assert abs(float(g.translation_angle_error_deg(-t, t)) - 180.0) < 1e-12
    small = np.array([1.0, 1e-9, 0.0])  # arccos of the cosine would round this to 0
    assert abs(float(g.translation_angle_error_deg(small, t)) - math.degrees(1e-9)) < 1e-15
    assert np.isnan(g.translation_angle_error_deg(np.zeros(3), t))
    assert np.isnan(g.translation_angle_error_deg(t, np.zeros(3)))
    batch = g.translation_angle_error_deg(np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 3.0]]), np.array([t, t]))
    np.testing.assert_allclose(batch, [45.0, 90.0], atol=1e-12)


def test_rays_through_given_pixels_match_the_pixel_grid_rays():
    K = np.array([[50.0, 0.3, 31.0], [0.0, 52.0, 23.5], [0.0, 0.0, 1.0]])  # with skew
    grid = g.pixel_rays(K, 4, 5)
    xy = np.array([[0.5, 0.5], [4.5, 3.5], [2.5, 1.5]])  # pixel centres (0, 0), (4, 3), (2, 1)
    np.testing.assert_allclose(g.rays_through(K, xy), [grid[0, 0], grid[3, 4], grid[1, 2]], atol=1e-12)
    np.testing.assert_allclose(K @ g.rays_through(K, xy).T, np.column_stack([xy, np.ones(3)]).T, atol=1e-12)
