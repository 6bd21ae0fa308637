"""``NetworkPredictor``: the trained network behind the pipeline's ``Predictor`` protocol (numpy in,
``FramePlanes`` / ``PairPrediction`` out), resizing each image to the network's input size."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from seqplanes import geometry, validate
from seqplanes.errors import InputError
from seqplanes.model.network import SIZE_DIVISOR, Network
from seqplanes.model.postprocess import frame_planes, pair_prediction
from seqplanes.model.weights import FALLBACK_INPUT_SIZE
from seqplanes.types import FramePlanes, PairPrediction


def resize_image(image: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """``[H, W, 3]`` uint8 -> ``[1, 3, h, w]`` float32 in [0, 1] at ``size = (w, h)`` (bilinear, antialiased
    when shrinking, so the pixel-centre convention of ``geometry.scale_intrinsics`` holds)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be [H, W, 3] uint8, got {image.shape} {image.dtype}")
    x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
    w, h = size
    if (image.shape[1], image.shape[0]) != (w, h):
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True).clamp(0.0, 1.0)
    return x


class NetworkPredictor:
    """``Predictor`` over a :class:`Network`: ``encode`` resizes to ``input_size = (W, H)`` (multiples of 32),
    scales ``K`` with it and returns the frame's planes at that resolution plus the plane embeddings as the
    opaque encoding; ``pair`` runs the pair head and extracts matches (``theta``, filter limits)."""

    def __init__(self, network: Network, input_size: tuple[int, int] = FALLBACK_INPUT_SIZE, theta: float = 0.17,
                 max_normal_deg: float = 45.0, max_offset_m: float = 1.0, device: str | torch.device = "cpu"):
        W, H = (int(v) for v in input_size)
        if W <= 0 or H <= 0 or W % SIZE_DIVISOR or H % SIZE_DIVISOR:
            raise InputError(f"network input size {W}x{H} must be positive multiples of {SIZE_DIVISOR} "
                             "(e.g. 256x192 or 640x480)")
        if not 0.0 <= theta < 1.0:
            raise InputError(f"match threshold theta={theta} must be in [0, 1) (paper: 0.17)")
        if not isinstance(device, torch.device):
            device = validate.device(device)
        self.network = network.to(device).eval()
        self.device = torch.device(device)
        self.input_size = (W, H)
        self.theta, self.max_normal_deg, self.max_offset_m = float(theta), float(max_normal_deg), float(max_offset_m)

    def encode(self, index: int, image: np.ndarray, K: np.ndarray) -> tuple[FramePlanes, object]:
        W, H = self.input_size
        K_net = geometry.scale_intrinsics(K, W / image.shape[1], H / image.shape[0])
        x = resize_image(image, self.input_size).to(self.device)
        K_t = torch.as_tensor(K_net, dtype=torch.float32, device=self.device)[None]
        with torch.no_grad():
            enc = self.network.encode(x, K_t)
        planes = frame_planes(enc, 0, self.input_size, K_net)
        return planes, {"plane_embed": enc["plane_embed"]}

    def pair(self, a: int, enc_a: object, b: int, enc_b: object, planes_a: FramePlanes,
             planes_b: FramePlanes) -> PairPrediction:
        with torch.no_grad():
            out = self.network.pair(enc_a, enc_b)
        return pair_prediction(out, planes_a, planes_b, a, b, theta=self.theta, max_normal_deg=self.max_normal_deg,
                               max_offset_m=self.max_offset_m)
