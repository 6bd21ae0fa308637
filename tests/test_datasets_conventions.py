"""Every dataset-convention conversion of seqplanes.datasets.conventions on a case with a known answer."""

import math

import numpy as np
import pytest
from _datasets_fixtures import nopesac_rel_pose
from scipy.spatial.transform import Rotation

from seqplanes import geometry as g
from seqplanes.datasets import conventions as conv


def _random_pose(rng, scale=2.0):
    return g.make_pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3) * scale)


def test_quaternion_order_known_rotation():
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)  # 90 degrees about z
    q_xyzw = conv.quat_xyzw_from_wxyz([c, 0.0, 0.0, s])
    np.testing.assert_allclose(q_xyzw, [0.0, 0.0, s, c])
    np.testing.assert_allclose(g.quat_to_matrix(q_xyzw), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(conv.quat_wxyz_from_xyzw(q_xyzw), [c, 0.0, 0.0, s])
    with pytest.raises(ValueError, match="4 components"):
        conv.quat_xyzw_from_wxyz([1.0, 0.0, 0.0])


def test_pose_from_position_rotation_and_bad_input():
    T = conv.pose_from_position_rotation([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(T, g.make_pose(np.eye(3), [1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="position"):
        conv.pose_from_position_rotation([1.0, 2.0], [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-zero"):
        conv.pose_from_position_rotation([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0])


def test_opengl_to_opencv_forward_motion():
    # Camera "1" is camera "0" moved 1 m along its viewing direction: camera "0" sits 1 m behind it, which is
    # +z in OpenGL axes (z points backward) and -z in OpenCV axes (z points forward).
    T_gl = g.make_pose(np.eye(3), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(conv.opencv_from_opengl_relative(T_gl)[:3, 3], [0.0, 0.0, -1.0])


def test_opengl_to_opencv_yaw_flips_sign():
    # A turn by theta about OpenGL's up axis (+y) is a turn by -theta about OpenCV's y (which points down).
    theta = 0.3
    R_gl = Rotation.from_rotvec([0.0, theta, 0.0]).as_matrix()
    T = conv.opencv_from_opengl_relative(g.make_pose(R_gl, np.zeros(3)))
    np.testing.assert_allclose(T[:3, :3], Rotation.from_rotvec([0.0, -theta, 0.0]).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(conv.opencv_from_opengl_relative(T), g.make_pose(R_gl, np.zeros(3)), atol=1e-12)
    with pytest.raises(ValueError, match="4, 4"):
        conv.opencv_from_opengl_relative(np.eye(3))


def test_rel_pose_of_nopesac_is_cam_a_from_cam_b_with_view1_as_a():
    rng = np.random.default_rng(0)
    for _ in range(5):
        P0, P1 = _random_pose(rng), _random_pose(rng)
        rel = nopesac_rel_pose(P0, P1)
        T = conv.cam_a_from_cam_b_from_rel_pose(rel)
        # a = view "1", b = view "0": cam_a_from_cam_b = inv(world_from_cam1) @ world_from_cam0
        np.testing.assert_allclose(T, g.relative_pose(P1, P0), atol=1e-12)
        back = conv.rel_pose_from_cam_a_from_cam_b(T)
        np.testing.assert_allclose(back["position"], rel["position"], atol=1e-12)
        np.testing.assert_allclose(back["rotation"], rel["rotation"], atol=1e-12)
    assert conv.REFERENCE_VIEW == "1" and conv.OTHER_VIEW == "0"
    with pytest.raises(ValueError, match="position"):
        conv.cam_a_from_cam_b_from_rel_pose({"rotation": [1, 0, 0, 0]})


def test_habitat_camera_axes():
    # The Habitat agent at the identity looks along world -z with world +y up: our camera's forward (+z) is
    # world -z and its down (+y) is world -y.
    W = conv.world_from_cam_from_habitat([0.5, 1.0, -2.0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(W[:3, 2], [0.0, 0.0, -1.0])
    np.testing.assert_allclose(W[:3, 1], [0.0, -1.0, 0.0])
    np.testing.assert_allclose(W[:3, 3], [0.5, 1.0, -2.0])


def test_sparseplanes_rel_pose_agrees_with_their_cameras():
    # SparsePlanes: rel_pose is "A's pose in B's frame" (A = view "0", B = view "1") in Habitat axes.
    rng = np.random.default_rng(1)
    for _ in range(5):
        cams = [(rng.normal(size=3), Rotation.random(random_state=rng).as_quat()) for _ in range(2)]
        wgl = [conv.pose_from_position_rotation(p, conv.quat_wxyz_from_xyzw(q)) for p, q in cams]
        A_in_B = np.linalg.inv(wgl[1]) @ wgl[0]
        q = conv.quat_wxyz_from_xyzw(g.matrix_to_quat(A_in_B[:3, :3]))
        T = conv.cam_a_from_cam_b_from_rel_pose({"position": A_in_B[:3, 3].tolist(), "rotation": q.tolist()})
        wcv = [conv.world_from_cam_from_habitat(p, conv.quat_wxyz_from_xyzw(q)) for p, q in cams]
        np.testing.assert_allclose(T, g.relative_pose(wcv[1], wcv[0]), atol=1e-12)


def test_nd_to_param_floor_below_camera():
    # A floor 1.5 m below an OpenCV camera (y down): n = (0, 1, 0), d = 1.5, stored as n * d = (0, 1.5, 0).
    p = conv.param_from_nd([0.0, 1.5, 0.0])
    np.testing.assert_allclose(p, [0.0, 1.0 / 1.5, 0.0])
    n, d = g.param_to_plane(p)
    np.testing.assert_allclose(n, [0.0, 1.0, 0.0])
    assert d == pytest.approx(1.5)
    # the ray (0, 0.5, 1) meets that floor at z = 1.5 / 0.5 = 3
    assert 1.0 / (p @ np.array([0.0, 0.5, 1.0])) == pytest.approx(3.0)
    # PlaneRecTR++'s reader divides by |v|^2: the same thing; and the map is its own inverse
    v = np.array([[0.3, -1.2, 2.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(conv.param_from_nd(v), v / (v**2).sum(1, keepdims=True))
    np.testing.assert_allclose(conv.nd_from_param(conv.param_from_nd(v)), v)
    with pytest.raises(ValueError, match="zero"):
        conv.param_from_nd([0.0, 0.0, 0.0])


def test_integer_pixel_centres_give_the_same_rays():
    K = np.array([[577.6, 0.0, 318.9], [0.0, 578.7, 242.7], [0.0, 0.0, 1.0]])
    K_ours = conv.intrinsics_from_integer_centres(K)
    for u, v in ((0, 0), (639, 479), (100, 37)):
        theirs = np.linalg.inv(K) @ [u, v, 1.0]
        ours = g.pixel_rays(K_ours, 480, 640)[v, u]
        np.testing.assert_allclose(ours, theirs, atol=1e-12)
    np.testing.assert_allclose(conv.integer_centre_intrinsics(K_ours), K)


def test_scannetv1_intrinsics_match_planerectr_rays():
    K640 = [[517.97, 0, 320], [0, 517.97, 240], [0, 0, 1]]
    K = conv.scannetv1_intrinsics(K640, 256, 192)
    np.testing.assert_allclose(K, [[517.97 * 0.4, 0, 128.5], [0, 517.97 * 0.4, 96.5], [0, 0, 1]])
    rays = g.pixel_rays(K, 192, 256)
    for x, y in ((0, 0), (255, 191), (17, 150)):
        theirs = np.linalg.inv(np.array(K640, dtype=float)) @ [x / 256 * 640, y / 192 * 480, 1.0]
        np.testing.assert_allclose(rays[y, x], theirs, atol=1e-12)


def test_images_and_depth_units():
    bgr = np.zeros((2, 2, 3), np.uint8)
    bgr[..., 0] = 255  # blue in BGR
    assert conv.rgb_from_bgr(bgr)[0, 0].tolist() == [0, 0, 255]
    with pytest.raises(ValueError, match="H, W, 3"):
        conv.rgb_from_bgr(np.zeros((2, 2)))
    d = conv.metres_from_millimetres(np.array([[0, 1500]], np.uint16))
    assert d.dtype == np.float32 and d.tolist() == [[0.0, 1.5]]


def test_mp3d_intrinsics_are_habitat_hfov():
    # the renders' hfov gives f = 517.9728; the released code (and so the data's planes) uses 517.97
    f = (640 / 2) / math.tan(math.radians(63.414969) / 2)
    assert conv.MP3D_K[0, 0] == pytest.approx(f, abs=5e-3)
    np.testing.assert_allclose(conv.MP3D_K, g.intrinsics_from_fov(63.414969, 640, 480), atol=5e-3)
