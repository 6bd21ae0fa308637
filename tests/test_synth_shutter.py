"""The synthetic camera's shutter: several rays per pixel anti-alias the colour towards what a sensor with real pixel
area records, a turn during the exposure blurs along the direction it moves the image, the ground truth stays the
centre ray's, and the per-frame draws are deterministic and bounded."""

import math

import numpy as np
import pytest
import torch

from seqplanes.errors import InputError
from seqplanes.geometry import intrinsics_from_fov
from seqplanes.synth.dataset import SynthPairDataset
from seqplanes.synth.furnish import build_room
from seqplanes.synth.render import Exposure, RoomRenderer, Shutter
from seqplanes.synth.shards import dataset_from_spec, dataset_spec
from seqplanes.synth.trajectories import random_view
from seqplanes.train.loop import DataSpec

W, H = 96, 72


@pytest.fixture(scope="module")
def view():
    room = build_room(21, "procedural")
    renderer = RoomRenderer(room, texel=0.02, nthreads=1)
    K = intrinsics_from_fov(65.0, W, H)
    T, _ = random_view(room, renderer, K, W, H, np.random.default_rng(4))
    return renderer, T, K


def _f(image):
    return image.astype(np.float64)


def test_one_ray_is_the_plain_render_and_ground_truth_never_changes(view):
    renderer, T, K = view
    plain = renderer.render(T, K, W, H)
    same = renderer.render(T, K, W, H, exposure=Exposure(1))
    assert np.array_equal(plain.image, same.image)
    blurred = renderer.render(T, K, W, H, exposure=Exposure(8, (0.0, 3.0 / K[0, 0], 0.0)))
    assert not np.array_equal(plain.image, blurred.image)
    for name in ("depth", "plane_ids", "ids", "areas", "normals", "offsets", "K", "world_from_cam"):
        assert np.array_equal(getattr(plain, name), getattr(blurred, name)), name


def test_samples_converge_to_the_pixel_area_average(view):
    """Against a 6x-supersampled box-filtered reference, 16 stratified rays per pixel are much closer than one."""
    renderer, T, K = view
    s = 6
    Ks = K.copy()
    Ks[:2] *= s  # pixel (u, v) of the big image covers 1 / s of pixel (u / s, v / s)
    big = _f(renderer.render(T, Ks, W * s, H * s).image)
    ref = big.reshape(H, s, W, s, 3).mean(axis=(1, 3))
    one = np.abs(_f(renderer.render(T, K, W, H).image) - ref).mean()
    many = np.abs(_f(renderer.render(T, K, W, H, exposure=Exposure(16)).image) - ref).mean()
    assert many < 0.7 * one, (one, many)  # measured: 0.61 (the rest: averaging after the tone curve)


def _gradient_energy(image):
    """Mean squared horizontal and vertical differences (blur keeps an edge's total variation, not its energy)."""
    grey = _f(image).mean(-1)
    return (np.diff(grey, axis=1) ** 2).mean(), (np.diff(grey, axis=0) ** 2).mean()


def test_a_turn_blurs_along_the_image_motion_it_causes(view):
    renderer, T, K = view
    still_x, still_y = _gradient_energy(renderer.render(T, K, W, H, exposure=Exposure(8)).image)
    theta = 4.0 / K[0, 0]  # four pixels at the image centre
    yaw_x, yaw_y = _gradient_energy(renderer.render(T, K, W, H, exposure=Exposure(8, (0.0, theta, 0.0))).image)
    pitch_x, pitch_y = _gradient_energy(renderer.render(T, K, W, H, exposure=Exposure(8, (theta, 0.0, 0.0))).image)
    # a turn about the camera's y axis moves the image sideways: horizontal detail goes, vertical detail stays
    # (measured: energy ratios 0.53 / 0.85 for the yaw, 0.45 / 0.88 for the pitch)
    assert yaw_x < 0.65 * still_x and yaw_y > 0.75 * still_y, (still_x, yaw_x, still_y, yaw_y)
    assert pitch_y < 0.65 * still_y and pitch_x > 0.75 * still_x, (still_x, pitch_x, still_y, pitch_y)


def test_exposure_samples_are_stratified_over_the_pixel_and_the_exposure():
    K = intrinsics_from_fov(60.0, W, H)
    rays = Exposure(16, (0.0, 0.01, 0.0)).rays(np.eye(4), K)
    offsets = np.array([[K[0, 2] - Kk[0, 2], K[1, 2] - Kk[1, 2]] for _, Kk in rays])
    assert np.abs(offsets).max() < 0.5
    counts = np.histogram2d(offsets[:, 0], offsets[:, 1], bins=2, range=[[-0.5, 0.5], [-0.5, 0.5]])[0]
    assert counts.min() >= 3  # every quarter of the pixel is sampled (16 random draws often miss one)
    turns = np.array([math.atan2(Tk[0, 2], Tk[2, 2]) for Tk, _ in rays])
    np.testing.assert_allclose(np.sort(turns), np.linspace(-0.5, 0.5, 17)[:-1] * 0.01 + 0.01 / 32, atol=1e-9)
    assert Exposure(1).rays(np.eye(4), K)[0][1].tolist() == K.tolist()


def test_shutter_draws_bounded_blur_with_the_asked_frequency():
    K = intrinsics_from_fov(60.0, W, H)
    shutter = Shutter(4, 3.0, blur_prob=0.3)
    rng = np.random.default_rng(0)
    draws = [shutter.draw(rng, K) for _ in range(4000)]
    lengths = np.array([math.hypot(*e.rotation[:2]) * K[0, 0] for e in draws])
    assert all(e.samples == 4 for e in draws)
    assert abs((lengths > 0).mean() - 0.3) < 0.03
    blurred = lengths[lengths > 0]
    assert blurred.max() <= 3.0 + 1e-9 and abs(np.median(blurred) - 1.5) < 0.15
    again = np.random.default_rng(0)
    assert [shutter.draw(again, K) for _ in range(10)] == draws[:10]
    assert Shutter(4).draw(np.random.default_rng(1), K) == Exposure(4)


def test_bad_shutters_are_refused_with_the_fix():
    with pytest.raises(ValueError, match="samples"):
        Shutter(0)
    with pytest.raises(ValueError, match="needs samples >= 2"):
        Shutter(1, 2.0)
    with pytest.raises(ValueError, match="blur_prob"):
        Shutter(4, 2.0, blur_prob=1.5)
    with pytest.raises(ValueError, match="samples"):
        Exposure(0)
    with pytest.raises(InputError, match="`shutter_samples` >= 2"):
        DataSpec(style="procedural", motion_blur_px=2.0)
    with pytest.raises(InputError, match="shutter_samples"):
        DataSpec(style="procedural", shutter_samples=0)
    assert DataSpec(style="procedural", shutter_samples=4, motion_blur_px=2.0).shutter == Shutter(4, 2.0)


def test_datasets_with_a_shutter_are_deterministic_and_round_trip_through_shard_specs():
    plain = SynthPairDataset(5, 8, (64, 48), style="procedural")
    shutter = Shutter(4, 2.0, blur_prob=1.0)
    shut = SynthPairDataset(5, 8, (64, 48), style="procedural", shutter=shutter)
    a, b = shut[1], shut[1]
    assert all(torch.equal(a[v]["image"], b[v]["image"]) for v in ("a", "b"))
    p = plain[1]
    assert not torch.equal(p["a"]["image"], a["a"]["image"])
    assert torch.equal(p["a"]["depth"], a["a"]["depth"]) and torch.equal(p["b"]["masks"], a["b"]["masks"])
    assert "shutter" not in dataset_spec(plain)  # stores made before the shutter existed still match
    assert dataset_from_spec(dataset_spec(shut), 8).shutter == shutter
    assert dataset_from_spec(dataset_spec(plain), 8).shutter == Shutter()
