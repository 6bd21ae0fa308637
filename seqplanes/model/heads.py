"""Per-query prediction heads of PlaneRecTR: class, plane parameter p = n/d, mask and depth embeddings,
and the plane-level module (masks and depth maps as dot products with the stride-4 E_pixel)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from seqplanes.model.config import HeadConfig
from seqplanes.model.precision import float32_region


class MLP(nn.Module):
    """Linear layers of widths ``dims[0] -> dims[1] -> ... -> dims[-1]`` with ReLU between (none after the last)."""

    def __init__(self, dims: list[int]):
        super().__init__()
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = F.relu(x)
        return x


class PlaneHeads(nn.Module):
    """``forward(E_plane [B, N, C], E_pixel [B, C, h, w])`` -> dict with

    * ``logits [B, N, 3]``: 0 = non-plane, 1 = plane, 2 = no-object;
    * ``params [B, N, 3]``: ``p = n / d`` in 1/m, a plain linear map. E_plane is LayerNorm'ed, so at
      initialisation each component has std ~0.58 (PyTorch's default Linear init), i.e. ``|p|`` ~ 1/m: the
      indoor range (|p| ~ 0.2-1 1/m, planes 1-5 m away) is reached without any rescaling;
    * ``mask_logits [B, N, h, w]``: mask embedding . E_pixel;
    * ``depth_maps [B, N, h, w]``: ``softplus(depth embedding . E_pixel + b)`` metres, with the fixed
      ``b = softplus^-1(depth_init)`` so a zero dot product means ``depth_init`` (2 m). softplus keeps the
      depth positive with a gradient that neither explodes (exp) nor dies (ReLU).
    """

    def __init__(self, dim: int, config: HeadConfig):
        super().__init__()
        self.class_embed = nn.Linear(dim, 3)
        self.param_embed = nn.Linear(dim, 3)
        self.mask_embed = MLP([dim] * (config.mlp_layers + 1))
        self.depth_embed = MLP([dim] * (config.mlp_layers + 1))
        self.depth_bias = math.log(math.expm1(config.depth_init))

    def forward(self, plane_embed: torch.Tensor, pixel_embed: torch.Tensor) -> dict[str, torch.Tensor]:
        with float32_region(plane_embed):  # the predictions themselves stay float32 (model/precision.py)
            plane_embed, pixel_embed = plane_embed.float(), pixel_embed.float()
            mask_logits = torch.einsum("bnc,bchw->bnhw", self.mask_embed(plane_embed), pixel_embed)
            depth = torch.einsum("bnc,bchw->bnhw", self.depth_embed(plane_embed), pixel_embed)
            return {
                "logits": self.class_embed(plane_embed),
                "params": self.param_embed(plane_embed),
                "mask_logits": mask_logits,
                "depth_maps": F.softplus(depth + self.depth_bias),
            }
