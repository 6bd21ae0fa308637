"""The PlaneRecTR++ network: per-frame ``encode`` (backbone, pixel decoder, masked-attention decoder, heads)
and the per-pair ``pair`` head. Predictions only; losses live in ``seqplanes.train``."""

from __future__ import annotations

import torch
from torch import nn

from seqplanes.model.backbone import ResNet
from seqplanes.model.config import ModelConfig
from seqplanes.model.heads import PlaneHeads
from seqplanes.model.pair_head import PairHead
from seqplanes.model.pixel_decoder import build_pixel_decoder
from seqplanes.model.precision import float32_region
from seqplanes.model.query_decoder import MaskedAttentionDecoder

PREDICTION_KEYS = ("logits", "params", "mask_logits", "depth_maps")
SIZE_DIVISOR = 32  # the coarsest feature map is at stride 32


def check_frame_inputs(images: torch.Tensor, K: torch.Tensor, name: str = "images") -> None:
    """``ValueError`` naming the shapes unless ``images [B, 3, H, W]`` float with H, W multiples of 32 and
    ``K [B, 3, 3]``. Images are not padded: the caller resizes (``NetworkPredictor`` does) so the
    segmentation keeps the exact pixel grid of its ``K``."""
    if images.ndim != 4 or images.shape[1] != 3 or not images.is_floating_point():
        raise ValueError(f"{name} must be a float tensor [B, 3, H, W] in [0, 1], got {tuple(images.shape)} "
                         f"{images.dtype}")
    H, W = images.shape[-2:]
    if H % SIZE_DIVISOR or W % SIZE_DIVISOR:
        raise ValueError(f"{name} height and width must be multiples of {SIZE_DIVISOR}, got {H}x{W} (H x W); "
                         "resize to e.g. 256x192 or 640x480 (W x H) and scale K with it")
    if K.shape != (images.shape[0], 3, 3):
        raise ValueError(f"K must be [B, 3, 3] with B = {images.shape[0]}, got {tuple(K.shape)}")


class Network(nn.Module):
    """``Network(config)`` builds a randomly initialised model (load weights with ``weights.load``).

    ``encode(images [B, 3, H, W] in [0, 1], K [B, 3, 3])`` -> dict (docs/architecture.md):
    ``logits [B, N, 3]``, ``params [B, N, 3]``, ``mask_logits [B, N, H/4, W/4]``,
    ``depth_maps [B, N, H/4, W/4]``, ``plane_embed [B, N, C]``, ``aux`` (list of ``num_layers`` dicts with the
    four prediction keys, earliest first: ``aux[0]`` from the learned queries before the first layer,
    ``aux[i]`` after layer ``i``; the top level holds the prediction after the last layer, as in
    Mask2Former) and ``K``.
    ``pair(enc_a, enc_b)`` -> ``cam_a_from_cam_b [B, 4, 4]``, ``translation [B, 3]``, ``quaternion [B, 4]``,
    ``corr [B, N, N]``.
    """

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config or ModelConfig.paper()
        c = self.config
        self.backbone = ResNet(c.backbone)
        self.pixel_decoder = build_pixel_decoder(self.backbone.out_channels, c.hidden, c.pixel_decoder)
        self.decoder = MaskedAttentionDecoder(c.hidden, c.decoder)
        self.heads = PlaneHeads(c.hidden, c.heads)
        self.pair_head = PairHead(c.hidden, c.decoder.num_queries, c.pair)

    @property
    def num_queries(self) -> int:
        return self.config.decoder.num_queries

    def encode(self, images: torch.Tensor, K: torch.Tensor) -> dict:
        check_frame_inputs(images, K)
        multi_scale, pixel_embed = self.pixel_decoder(self.backbone(images))
        plane_embed, predictions = self.decoder(multi_scale, pixel_embed, self.heads)
        return {**predictions[-1], "plane_embed": plane_embed, "aux": predictions[:-1], "K": K}

    def pair(self, enc_a: dict, enc_b: dict) -> dict:
        e_a, e_b = enc_a["plane_embed"], enc_b["plane_embed"]
        if e_a.shape != e_b.shape or e_a.ndim != 3:
            raise ValueError(f"pair needs two encodings with equal plane_embed [B, N, C], got {tuple(e_a.shape)} "
                             f"and {tuple(e_b.shape)}")
        with float32_region(e_a):  # see model/precision.py
            return self.pair_head(e_a.float(), e_b.float())

    def forward(self, images_a: torch.Tensor, K_a: torch.Tensor, images_b: torch.Tensor | None = None,
                K_b: torch.Tensor | None = None) -> dict:
        """``{"a": enc_a}``, or with a second view ``{"a": enc_a, "b": enc_b, "pair": pair(enc_a, enc_b)}``.
        Both views go through the backbone as one batch when their sizes agree."""
        if images_b is None:
            return {"a": self.encode(images_a, K_a)}
        if K_b is None:
            raise ValueError("forward got images_b without K_b")
        if images_a.shape == images_b.shape:
            both = self.encode(torch.cat([images_a, images_b]), torch.cat([K_a, K_b]))
            B = images_a.shape[0]
            enc_a, enc_b = _split_encoding(both, B)
        else:
            enc_a, enc_b = self.encode(images_a, K_a), self.encode(images_b, K_b)
        return {"a": enc_a, "b": enc_b, "pair": self.pair(enc_a, enc_b)}


def _split_encoding(enc: dict, B: int) -> tuple[dict, dict]:
    def split(d: dict, part: slice) -> dict:
        out = {k: v[part] for k, v in d.items() if k != "aux"}
        if "aux" in d:
            out["aux"] = [split(a, part) for a in d["aux"]]
        return out

    return split(enc, slice(0, B)), split(enc, slice(B, None))
