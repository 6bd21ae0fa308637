"""Training augmentation: geometric (random scale, crop, flip) with K and the plane parameters kept consistent,
and photometric (colour jitter, grey, blur) that leaves all geometry untouched.

All randomness comes from an explicit ``torch.Generator`` so a resumed run sees exactly the same samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

PHOTOMETRIC_PRESETS = ("default", "strong")

# Rec. 601 luma, the usual weights for "grey"
_LUMA = torch.tensor([0.299, 0.587, 0.114])


def _uniform(g: torch.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=g))


@dataclass(frozen=True)
class GeometricAugment:
    """Random zoom-in (scale in ``[1, max_scale]`` then a crop back to the input size) and horizontal flip.

    How each field of a frame sample (docs/architecture.md) follows:

    * scale by ``s`` (actual factors ``sx = W'/W``, ``sy = H'/H``): ``fx, cx`` scale by ``sx``, ``fy, cy`` by ``sy``
      (continuous pixel coordinates scale exactly under ``align_corners=False`` resizing); depth and masks are
      resampled nearest-pixel-centre, so z-depth values are kept (zooming changes the focal length, not z).
    * crop at offset ``(ox, oy)``: ``cx -= ox``, ``cy -= oy``.
    * flip: pixel column ``u`` goes to ``W - 1 - u``, i.e. continuous ``x -> W - x``, so ``cx -> W - cx``. The
      flipped image is what a mirrored camera sees: camera-frame points become ``(-X, Y, Z)``, so each plane's
      ``p = n / d`` becomes ``(-p_x, p_y, p_z)`` (``d`` is unchanged) and planar depth from the new ``p`` and ``K``
      still equals the depth map. ``world_from_cam`` is right-multiplied by ``diag(-1, 1, 1, 1)``: a reflection,
      not a rigid pose, which is why flips are for monocular training only (pairs never flip).
    * instances whose mask falls under ``min_area`` pixels after the crop are dropped (with their label,
      parameters and id).

    Image sizes never change, so a batch still stacks.
    """

    max_scale: float = 1.5
    flip_prob: float = 0.5
    min_area: int = 16

    def __call__(self, frame: dict, generator: torch.Generator) -> dict:
        """An augmented copy of a frame sample (the input is not modified)."""
        if self.max_scale < 1.0:
            raise ValueError(f"GeometricAugment.max_scale must be >= 1 (zoom-in only), got {self.max_scale}")
        image, K = frame["image"], frame["K"].clone()
        _, H, W = image.shape
        depth, masks = frame["depth"], frame["masks"]
        s = _uniform(generator, 1.0, self.max_scale)
        W2, H2 = max(W, round(W * s)), max(H, round(H * s))
        if (W2, H2) != (W, H):
            image = F.interpolate(image[None], size=(H2, W2), mode="bilinear", align_corners=False)[0]
            depth = F.interpolate(depth[None, None], size=(H2, W2), mode="nearest-exact")[0, 0]
            if masks.shape[0]:
                masks = F.interpolate(masks[None].float(), size=(H2, W2), mode="nearest-exact")[0] > 0.5
            else:
                masks = masks.new_zeros((0, H2, W2))
            K[0, 0] *= W2 / W
            K[0, 2] *= W2 / W
            K[1, 1] *= H2 / H
            K[1, 2] *= H2 / H
        ox = int(torch.randint(0, W2 - W + 1, (), generator=generator))
        oy = int(torch.randint(0, H2 - H + 1, (), generator=generator))
        image = image[:, oy:oy + H, ox:ox + W]
        depth = depth[oy:oy + H, ox:ox + W]
        masks = masks[:, oy:oy + H, ox:ox + W]
        K[0, 2] -= ox
        K[1, 2] -= oy
        params = frame["params"].clone()
        world_from_cam = frame["world_from_cam"].clone()
        if float(torch.rand((), generator=generator)) < self.flip_prob:
            image, depth, masks = image.flip(-1), depth.flip(-1), masks.flip(-1)
            K[0, 2] = W - K[0, 2]
            params[:, 0] = -params[:, 0]
            world_from_cam[:, 0] = -world_from_cam[:, 0]
        keep = masks.flatten(1).sum(1) >= self.min_area
        out = dict(frame)
        out.update(
            image=image.contiguous(), K=K, depth=depth.contiguous(), masks=masks[keep].contiguous(),
            labels=frame["labels"][keep], params=params[keep], plane_ids=frame["plane_ids"][keep],
            world_from_cam=world_from_cam,
        )
        return out


@dataclass(frozen=True)
class PhotometricAugment:
    """Colour jitter (brightness, contrast, saturation, hue), random grey and random Gaussian blur of an image
    ``[3, H, W]`` in ``[0, 1]``; geometry (K, depth, masks) is untouched."""

    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.05  # fraction of a full turn
    grey_prob: float = 0.1
    blur_prob: float = 0.2
    blur_sigma: tuple[float, float] = (0.1, 1.5)
    # the camera differences of a real capture beyond a global jitter (all 0 by default: the random stream of the
    # default augmentation, and so a resumed run, is unchanged). ``channel_gain``: per-channel white-balance factors
    # in 1 +- it; ``gamma``: the tone curve x^g with log g uniform in +- log(1 + gamma); ``noise_prob``: share of
    # images given per-pixel Gaussian noise of a standard deviation drawn from ``noise_std``.
    channel_gain: float = 0.0
    gamma: float = 0.0
    noise_prob: float = 0.0
    noise_std: tuple[float, float] = (0.005, 0.03)

    @classmethod
    def preset(cls, name: str) -> PhotometricAugment:
        """``default`` (the shipped runs' augmentation) or ``strong`` (domain randomisation against the real-frame
        gap: wider jitter, white balance, tone curve, sensor noise, more blur)."""
        if name == "default":
            return cls()
        if name == "strong":
            return cls(brightness=0.4, contrast=0.4, saturation=0.4, hue=0.08, grey_prob=0.1, blur_prob=0.3,
                       blur_sigma=(0.1, 2.0), channel_gain=0.15, gamma=0.4, noise_prob=0.5)
        raise ValueError(f"photometric preset must be one of {PHOTOMETRIC_PRESETS}, got {name!r}")

    def __call__(self, image: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        if image.ndim != 3 or image.shape[0] != 3:
            raise ValueError(f"PhotometricAugment needs an image [3, H, W], got {tuple(image.shape)}")
        g = generator
        x = image * _uniform(g, 1 - self.brightness, 1 + self.brightness)
        grey = (x * _LUMA.to(x)[:, None, None]).sum(0, keepdim=True)
        c = _uniform(g, 1 - self.contrast, 1 + self.contrast)
        x = (x - grey.mean()) * c + grey.mean()
        grey = (x * _LUMA.to(x)[:, None, None]).sum(0, keepdim=True)
        x = grey + (x - grey) * _uniform(g, 1 - self.saturation, 1 + self.saturation)
        x = _rotate_hue(x, 2 * math.pi * _uniform(g, -self.hue, self.hue))
        if float(torch.rand((), generator=g)) < self.grey_prob:
            x = (x * _LUMA.to(x)[:, None, None]).sum(0, keepdim=True).expand(3, -1, -1)
        if float(torch.rand((), generator=g)) < self.blur_prob:
            x = gaussian_blur(x, _uniform(g, *self.blur_sigma))
        if self.channel_gain > 0:
            gains = 1 + self.channel_gain * (2 * torch.rand(3, generator=g) - 1)
            x = x * gains.to(x)[:, None, None]
        if self.gamma > 0:
            x = x.clamp(0.0, 1.0) ** math.exp(_uniform(g, -math.log1p(self.gamma), math.log1p(self.gamma)))
        if self.noise_prob > 0 and float(torch.rand((), generator=g)) < self.noise_prob:
            x = x + _uniform(g, *self.noise_std) * torch.randn(x.shape, generator=g).to(x)
        return x.clamp(0.0, 1.0).contiguous()


def _rotate_hue(x: torch.Tensor, angle: float) -> torch.Tensor:
    """Rotate the chroma of an RGB image ``[3, H, W]`` by ``angle`` radians about the grey axis (YIQ plane)."""
    if angle == 0.0:
        return x
    rgb2yiq = torch.tensor(
        [[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], dtype=x.dtype, device=x.device
    )
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=x.dtype, device=x.device)
    M = torch.linalg.inv(rgb2yiq) @ rot @ rgb2yiq
    return torch.einsum("ij,jhw->ihw", M, x)


def gaussian_blur(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of ``[C, H, W]`` with reflect padding (kernel radius ``ceil(3 sigma)``)."""
    r = max(1, math.ceil(3 * sigma))
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    C = x.shape[0]
    y = F.pad(x[None], (r, r, 0, 0), mode="reflect")
    y = F.conv2d(y, k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    y = F.pad(y, (0, 0, r, r), mode="reflect")
    y = F.conv2d(y, k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)
    return y[0]
