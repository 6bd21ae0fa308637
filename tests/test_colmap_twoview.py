"""The classical two-view peer (seqplanes.io.colmap): SIFT + matching + calibrated relative pose on rendered and real
pairs with known poses, and its failure branches."""

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from seqplanes import geometry as g
from seqplanes.colmap_runtime import pinhole_camera
from seqplanes.features.two_view import TwoViewEstimator, two_view_pose

TUM = Path(__file__).resolve().parents[1] / "examples" / "tum_fr3_office_17"


def _quad(c, u, v):
    c, u, v = (np.asarray(x, np.float32) for x in (c, u, v))
    return np.array([c, c + u, c + u + v, c + v], np.float32), np.array([[0, 1, 2], [0, 2, 3]], np.uint32)


def _box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    ex, ey, ez = np.diag(hi - lo)
    return [_quad(lo, ex, ey), _quad(lo + ez, ex, ey), _quad(lo, ey, ez), _quad(lo + ex, ey, ez),
            _quad(lo, ex, ez), _quad(lo + ey, ex, ez)]


@pytest.fixture(scope="module")
def rendered_room():
    """A 6 x 3 x 5 m room with a box, textured by a smooth 3D sum of sinusoids, ray-cast with open3d."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for V, F in _box([-3, -1.5, -2.5], [3, 1.5, 2.5]) + _box([0.5, 0.6, 0.8], [1.5, 1.5, 1.6]):
        scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F))
    rng = np.random.default_rng(0)
    waves = rng.normal(size=(48, 3))
    waves *= (rng.uniform(0.7, 7.0, size=(48, 1)) * 2 * np.pi) / np.linalg.norm(waves, axis=1, keepdims=True)
    phases = rng.uniform(0, 2 * np.pi, 48)
    W, H = 256, 192
    K = g.intrinsics_from_fov(65.0, W, H)

    def render(world_from_cam):
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K), o3d.core.Tensor(g.invert(world_from_cam)), W, H
        )
        t = scene.cast_rays(rays)["t_hit"].numpy()
        r = rays.numpy()
        X = r[..., :3] + r[..., 3:] * t[..., None]
        v = np.sin(X @ waves.T + phases).sum(-1)
        v = (v - v.min()) / np.ptp(v)
        return np.repeat((255 * v).astype(np.uint8)[..., None], 3, axis=-1)

    return render, K


def test_rendered_pair_recovers_rotation_and_translation_direction(rendered_room):
    render, K = rendered_room
    R0 = g.so3_exp(np.array([0.0, 1.0, 0.0]) * math.radians(35))
    axis = np.array([0.1, 1.0, 0.05]) / np.linalg.norm([0.1, 1.0, 0.05])
    world_from_a = g.make_pose(R0, [0.0, 0.2, -0.5])
    world_from_b = g.make_pose(R0 @ g.so3_exp(axis * math.radians(18)), [0.5, 0.1, -0.3])
    gt = g.relative_pose(world_from_a, world_from_b)
    res = two_view_pose(render(world_from_a), render(world_from_b), K, K)
    assert res.success, res.reason
    assert res.num_inliers >= 50 and res.num_inliers <= res.num_matches
    r_err = float(g.rotation_error_deg(res.cam_a_from_cam_b[:3, :3], gt[:3, :3]))
    assert r_err < 0.3
    t_dir = gt[:3, 3] / np.linalg.norm(gt[:3, 3])
    assert np.linalg.norm(res.cam_a_from_cam_b[:3, 3]) == pytest.approx(1.0)
    assert math.degrees(math.acos(np.clip(res.cam_a_from_cam_b[:3, 3] @ t_dir, -1, 1))) < 3.0


def _tum_frame(i):
    names = [line.split()[1] for line in (TUM / "rgb.txt").read_text().splitlines() if line and line[0] != "#"]
    rows = [line.split() for line in (TUM / "poses_at_frames.txt").read_text().splitlines() if line and line[0] != "#"]
    t, q = np.array(rows[i][1:4], float), np.array(rows[i][4:8], float)
    return np.asarray(Image.open(TUM / names[i]).convert("RGB")), g.make_pose(g.quat_to_matrix(q), t)


def test_real_tum_pair_rotation_error_is_small():
    K = np.loadtxt(TUM / "K.txt")
    img_a, world_from_a = _tum_frame(0)
    img_b, world_from_b = _tum_frame(2)
    gt = g.relative_pose(world_from_a, world_from_b)
    assert math.degrees(g.rotation_angle(gt[:3, :3])) > 4.0  # a real motion, not a near-identity pair
    res = TwoViewEstimator(max_features=2048).estimate(img_a, img_b, K, K)
    assert res.success, res.reason
    # measured 0.25 degrees; mocap ground truth itself carries a few tenths of a degree
    assert float(g.rotation_error_deg(res.cam_a_from_cam_b[:3, :3], gt[:3, :3])) < 1.5


def test_textureless_pair_fails_with_a_reason():
    flat = np.full((96, 128, 3), 128, np.uint8)
    res = two_view_pose(flat, flat, g.intrinsics_from_fov(60, 128, 96), g.intrinsics_from_fov(60, 128, 96))
    assert not res.success and res.cam_a_from_cam_b is None
    assert "keypoints" in res.reason


def test_unrelated_images_fail():
    rng = np.random.default_rng(1)
    a = np.repeat(rng.integers(0, 256, (96, 128, 1), dtype=np.uint8), 3, -1)
    b = np.repeat(rng.integers(0, 256, (96, 128, 1), dtype=np.uint8), 3, -1)
    K = g.intrinsics_from_fov(60, 128, 96)
    res = two_view_pose(a, b, K, K)
    assert not res.success and res.num_inliers < 15


def test_bad_inputs_raise():
    K = g.intrinsics_from_fov(60, 128, 96)
    skewed = K.copy()
    skewed[0, 1] = 2.0
    with pytest.raises(ValueError, match="skew"):
        pinhole_camera(skewed, 128, 96)
    img = np.zeros((96, 128, 3), np.float32)
    with pytest.raises(ValueError, match="uint8"):
        two_view_pose(img, img, K, K)
    with pytest.raises(ValueError, match="positive"):
        TwoViewEstimator(max_features=0)


@pytest.mark.slow
def test_synthetic_engine_pairs():
    """Frames rendered by the synthetic engine (a video trajectory at 320x240, frames 3 apart: 5-8 deg, ~0.2 m).

    Measured (seed 7): all three succeed with 0.4 deg rotation error; an inverted pose would be off by twice the
    rotation. Adjacent sparse-mode pairs of this engine (10-50% overlap, rotations up to 60 deg, plain walls)
    all fail at 256x192: the regime where the paper's classical peers fail too.
    """
    from seqplanes.synth.dataset import SynthFrameDataset

    frames = SynthFrameDataset(seed=7, length=8, size=(320, 240), mode="video", views_per_room=8)
    est = TwoViewEstimator()
    for i in (0, 2, 4):
        a, b = frames.render(i), frames.render(i + 3)
        gt = g.relative_pose(a.world_from_cam, b.world_from_cam)
        res = est.estimate(a.image, b.image, a.K, b.K)
        assert res.success, res.reason
        err = float(g.rotation_error_deg(res.cam_a_from_cam_b[:3, :3], gt[:3, :3]))
        assert err < min(1.5, 0.3 * math.degrees(g.rotation_angle(gt[:3, :3])))
