"""Augmentation keeps K, depth, masks and plane parameters consistent (planar depth from the new p and K equals
the new depth map), and photometric augmentation touches colour only."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from seqplanes.geometry import intrinsics_from_fov, planar_depth, planar_depth_torch
from seqplanes.train.augment import GeometricAugment, PhotometricAugment, gaussian_blur

H, W = 48, 64


def planar_frame(seed: int = 0) -> dict:
    """Three slanted planes filling the image (exact depth) and a non-plane block, off-centre principal point."""
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fov(70.0, W, H)
    K[0, 2] += 5.0
    K[1, 2] -= 3.0
    cols = [(0, 20), (20, 45), (45, 64)]
    masks, params, depth = [], [], np.zeros((H, W))
    for c0, c1 in cols:
        n = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
        n /= np.linalg.norm(n)
        p = n / rng.uniform(1.0, 3.0)
        m = np.zeros((H, W), bool)
        m[:, c0:c1] = True
        depth[m] = planar_depth(p, K, H, W)[m]
        masks.append(m)
        params.append(p)
    npm = np.zeros((H, W), bool)
    npm[30:40, 2:12] = True
    masks[0] &= ~npm
    depth[npm] = 1.7
    masks.append(npm)
    params.append(np.zeros(3))
    image = torch.as_tensor(rng.uniform(size=(3, H, W)), dtype=torch.float32)
    return {
        "image": image, "K": torch.as_tensor(K, dtype=torch.float32),
        "depth": torch.as_tensor(depth, dtype=torch.float32),
        "masks": torch.as_tensor(np.stack(masks)), "labels": torch.tensor([1, 1, 1, 0]),
        "params": torch.as_tensor(np.stack(params), dtype=torch.float32), "plane_ids": torch.tensor([5, 6, 7, 0]),
        "world_from_cam": torch.eye(4),
    }


def planar_depth_error(frame: dict) -> torch.Tensor:
    """Per plane target: max relative error of planar depth (from p, K) against the depth map, over its mask."""
    z = planar_depth_torch(frame["params"][None], frame["K"][None], H, W)[0]
    errs = []
    for k in range(len(frame["labels"])):
        if frame["labels"][k] != 1:
            continue
        m = frame["masks"][k]
        errs.append(((z[k][m] - frame["depth"][m]).abs() / frame["depth"][m]).max())
    return torch.stack(errs)


def test_planar_frame_is_consistent_before_augmentation():
    assert planar_depth_error(planar_frame()).max() < 1e-5


@pytest.mark.parametrize("seed", range(6))
def test_crop_and_flip_keep_planar_depth_exact(seed):
    frame = planar_frame(seed)
    aug = GeometricAugment(max_scale=1.0, flip_prob=0.5)
    out = aug(frame, torch.Generator().manual_seed(seed))
    assert out["image"].shape == frame["image"].shape and out["masks"].shape[-2:] == (H, W)
    assert planar_depth_error(out).max() < 1e-5


def test_flip_mirrors_image_mask_and_parameter_x():
    frame = planar_frame(1)
    out = GeometricAugment(max_scale=1.0, flip_prob=1.0)(frame, torch.Generator().manual_seed(0))
    torch.testing.assert_close(out["image"], frame["image"].flip(-1))
    torch.testing.assert_close(out["params"][:, 0], -frame["params"][:, 0])
    torch.testing.assert_close(out["params"][:, 1:], frame["params"][:, 1:])
    assert out["K"][0, 2].item() == pytest.approx(W - frame["K"][0, 2].item())
    assert torch.linalg.det(out["world_from_cam"][:3, :3]) < 0  # a reflection, documented as such
    assert planar_depth_error(out).max() < 1e-5


@pytest.mark.parametrize("seed", range(6))
def test_scale_and_crop_keep_planar_depth_within_resampling_error(seed):
    frame = planar_frame(seed)
    out = GeometricAugment(max_scale=1.5, flip_prob=0.5, min_area=1)(frame, torch.Generator().manual_seed(seed))
    # nearest resampling moves a depth sample by < 1 source pixel: a few per cent on these slanted planes,
    # where a K not updated with the zoom is off by ~ the zoom factor
    assert planar_depth_error(out).max() < 0.03
    assert out["K"][0, 0] >= frame["K"][0, 0]
    stale = dict(out, K=frame["K"])
    if out["K"][0, 0] > 1.1 * frame["K"][0, 0]:
        assert planar_depth_error(stale).max() > 0.05


def test_small_instances_are_dropped_with_their_fields():
    frame = planar_frame(2)
    out = GeometricAugment(max_scale=1.0, flip_prob=0.0, min_area=1000)(frame, torch.Generator().manual_seed(0))
    kept = frame["masks"].flatten(1).sum(1) >= 1000
    assert out["masks"].shape[0] == int(kept.sum())
    assert torch.equal(out["plane_ids"], frame["plane_ids"][kept])
    assert torch.equal(out["labels"], frame["labels"][kept])


def test_augmentation_is_a_function_of_the_generator_seed():
    frame = planar_frame(3)
    aug = GeometricAugment()
    a = aug(frame, torch.Generator().manual_seed(11))
    b = aug(frame, torch.Generator().manual_seed(11))
    assert torch.equal(a["image"], b["image"]) and torch.equal(a["K"], b["K"])
    ph = PhotometricAugment()
    assert torch.equal(ph(frame["image"], torch.Generator().manual_seed(4)),
                       ph(frame["image"], torch.Generator().manual_seed(4)))


def test_photometric_stays_in_range_and_grey_is_grey():
    img = planar_frame(0)["image"]
    out = PhotometricAugment(grey_prob=1.0, blur_prob=0.0)(img, torch.Generator().manual_seed(0))
    assert out.min() >= 0 and out.max() <= 1
    torch.testing.assert_close(out[0], out[1])
    torch.testing.assert_close(out[1], out[2])
    ident = PhotometricAugment(brightness=0, contrast=0, saturation=0, hue=0, grey_prob=0, blur_prob=0)
    torch.testing.assert_close(ident(img, torch.Generator().manual_seed(0)), img)
    with pytest.raises(ValueError, match=r"\[3, H, W\]"):
        PhotometricAugment()(img[:2], torch.Generator())


def test_gaussian_blur_preserves_constants_and_smooths():
    const = torch.full((3, 20, 30), 0.4)
    torch.testing.assert_close(gaussian_blur(const, 1.2), const)
    noise = torch.rand(3, 20, 30, generator=torch.Generator().manual_seed(0))
    assert gaussian_blur(noise, 1.2).std() < 0.6 * noise.std()


def test_photometric_strong_preset_adds_white_balance_tone_and_noise():
    default = PhotometricAugment.preset("default")
    assert default == PhotometricAugment()  # the shipped runs' augmentation, random stream unchanged
    image = torch.full((3, 48, 64), 0.5)
    # white balance alone: each channel scaled by one factor within 1 +- channel_gain
    wb = PhotometricAugment(brightness=0, contrast=0, saturation=0, hue=0, grey_prob=0, blur_prob=0,
                            channel_gain=0.2)
    y = wb(image, torch.Generator().manual_seed(3))
    per_channel = y.flatten(1)
    assert torch.allclose(per_channel.std(1), torch.zeros(3), atol=1e-7)
    gains = per_channel[:, 0] / 0.5
    assert ((gains - 1).abs() <= 0.2 + 1e-6).all() and gains.std() > 1e-3
    # noise alone: zero-mean, with a standard deviation inside the drawn range
    noisy = PhotometricAugment(brightness=0, contrast=0, saturation=0, hue=0, grey_prob=0, blur_prob=0,
                               noise_prob=1.0, noise_std=(0.02, 0.03))(image, torch.Generator().manual_seed(4))
    assert abs(float(noisy.mean()) - 0.5) < 0.003 and 0.018 < float(noisy.std()) < 0.032
    # the tone curve keeps black and white and moves mid-grey
    ramp = torch.linspace(0, 1, 64).expand(3, 48, 64).contiguous()
    tone = PhotometricAugment(brightness=0, contrast=0, saturation=0, hue=0, grey_prob=0, blur_prob=0, gamma=0.5)
    outs = [tone(ramp, torch.Generator().manual_seed(s)) for s in range(8)]
    assert all(float(o[..., 0].max()) == 0.0 and abs(float(o[..., -1].min()) - 1.0) < 1e-6 for o in outs)
    assert max(abs(float(o[0, 0, 32]) - float(ramp[0, 0, 32])) for o in outs) > 0.02
    strong = PhotometricAugment.preset("strong")
    a = strong(ramp, torch.Generator().manual_seed(5))
    assert a.shape == ramp.shape and 0 <= float(a.min()) and float(a.max()) <= 1
    assert torch.equal(a, strong(ramp, torch.Generator().manual_seed(5)))  # a function of the generator seed
    with pytest.raises(ValueError, match="strong"):
        PhotometricAugment.preset("extreme")
