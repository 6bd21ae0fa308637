"""Pixel decoders: backbone maps -> three coarse maps for the query decoder + the stride-4 embedding E_pixel.

Two variants: Mask2Former's multi-scale deformable-attention encoder (pure torch, ``grid_sample``) and a
convolutional FPN. Both return ``(multi_scale [stride 32, 16, 8], E_pixel [B, C, H/4, W/4])``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from seqplanes.model.backbone import group_norm
from seqplanes.model.config import PixelDecoderConfig


def sine_position_encoding(height: int, width: int, channels: int, device=None, dtype=None) -> torch.Tensor:
    """DETR's normalised 2D sine encoding ``[1, channels, H, W]``: the first half encodes y, the second x,
    each with interleaved sin/cos over ``channels / 2`` frequencies; coordinates are (index + 1) / size * 2pi.
    """
    if channels % 2:
        raise ValueError(f"sine position encoding needs an even channel count, got {channels}")
    half = channels // 2
    scale = 2 * math.pi
    y = (torch.arange(height, device=device, dtype=torch.float32) + 1) / (height + 1e-6) * scale
    x = (torch.arange(width, device=device, dtype=torch.float32) + 1) / (width + 1e-6) * scale
    dim_t = 10000.0 ** (2 * (torch.arange(half, device=device, dtype=torch.float32) // 2) / half)

    def encode(c: torch.Tensor) -> torch.Tensor:  # [L] -> [L, half], sin on even, cos on odd channels
        a = c[:, None] / dim_t
        return torch.stack([a[:, 0::2].sin(), a[:, 1::2].cos()], dim=-1).flatten(1)

    pos_y = encode(y)[:, None, :].expand(height, width, half)
    pos_x = encode(x)[None, :, :].expand(height, width, half)
    pos = torch.cat([pos_y, pos_x], dim=-1).permute(2, 0, 1)[None]
    return pos.to(dtype or torch.float32)


def _conv_gn(cin: int, cout: int, k: int, relu: bool) -> nn.Sequential:
    layers = [nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), group_norm(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    seq = nn.Sequential(*layers)
    nn.init.xavier_uniform_(seq[0].weight)
    return seq


# --------------------------------------------------------------------------------------------------
# Multi-scale deformable attention (Zhu et al. 2021), pure torch
# --------------------------------------------------------------------------------------------------


def ms_deform_attn_sample(
    value: torch.Tensor, shapes: list[tuple[int, int]], locations: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Bilinear multi-scale sampling: ``value [B, S, heads, D]`` (levels flattened, row-major, in ``shapes``
    order), ``locations [B, Q, heads, L, P, 2]`` (x, y in [0, 1], pixel-centre convention),
    ``weights [B, Q, heads, L, P]`` -> ``[B, Q, heads * D]``. Samples outside a map read zeros."""
    B, _, heads, D = value.shape
    Q, P = locations.shape[1], locations.shape[4]
    grids = 2.0 * locations - 1.0  # grid_sample's align_corners=False convention matches (i + 0.5) / size
    out = value.new_zeros(B * heads, D, Q, P)
    start = 0
    for lvl, (h, w) in enumerate(shapes):
        v = value[:, start:start + h * w].permute(0, 2, 3, 1).reshape(B * heads, D, h, w)
        start += h * w
        g = grids[:, :, :, lvl].permute(0, 2, 1, 3, 4).reshape(B * heads, Q, P, 2)
        s = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)  # [B*h, D, Q, P]
        a = weights[:, :, :, lvl].permute(0, 2, 1, 3).reshape(B * heads, 1, Q, P)
        out = out + s * a
    return out.sum(-1).view(B, heads, D, Q).permute(0, 3, 1, 2).reshape(B, Q, heads * D)


class MSDeformAttn(nn.Module):
    """Multi-scale deformable self-attention: each query attends to ``points`` learned offsets around its
    reference point on every level, with softmax weights over levels x points, per head."""

    def __init__(self, dim: int, levels: int, heads: int, points: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"deformable attention dim {dim} not divisible by heads {heads}")
        self.levels, self.heads, self.points = levels, heads, points
        self.sampling_offsets = nn.Linear(dim, heads * levels * points * 2)
        self.attention_weights = nn.Linear(dim, heads * levels * points)
        self.value_proj = nn.Linear(dim, dim)
        self.output_proj = nn.Linear(dim, dim)
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # Deformable DETR's init: head h starts looking along direction 2 pi h / heads, point k at k+1 pixels.
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.heads, dtype=torch.float32) * (2 * math.pi / self.heads)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = grid / grid.abs().max(-1, keepdim=True).values
        grid = grid[:, None, None, :].repeat(1, self.levels, self.points, 1)
        grid = grid * torch.arange(1, self.points + 1, dtype=torch.float32)[None, None, :, None]
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.flatten())
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, query: torch.Tensor, reference: torch.Tensor, value: torch.Tensor,
                shapes: list[tuple[int, int]]) -> torch.Tensor:
        """``query [B, Q, C]``, ``reference [B, Q, 2]`` (x, y in [0, 1]), ``value [B, S, C]`` -> ``[B, Q, C]``."""
        B, Q, C = query.shape
        H, L, P = self.heads, self.levels, self.points
        v = self.value_proj(value).view(B, value.shape[1], H, C // H)
        offsets = self.sampling_offsets(query).view(B, Q, H, L, P, 2)
        attn = self.attention_weights(query).view(B, Q, H, L * P).softmax(-1).view(B, Q, H, L, P)
        # offsets are in pixels of each level: divide by (W_l, H_l)
        norm = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype, device=query.device)
        locations = reference[:, :, None, None, None, :] + offsets / norm[None, None, None, :, None, :]
        return self.output_proj(ms_deform_attn_sample(v, shapes, locations, attn))


class DeformableEncoderLayer(nn.Module):
    """Post-norm encoder layer: deformable self-attention over all levels, then FFN."""

    def __init__(self, dim: int, levels: int, heads: int, points: int, ffn: int):
        super().__init__()
        self.attn = MSDeformAttn(dim, levels, heads, points)
        self.norm1 = nn.LayerNorm(dim)
        self.linear1 = nn.Linear(dim, ffn)
        self.linear2 = nn.Linear(ffn, dim)
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, src, pos, reference, shapes):
        src = self.norm1(src + self.attn(src + pos, reference, src, shapes))
        return self.norm2(src + self.linear2(F.relu(self.linear1(src))))


def _reference_points(shapes: list[tuple[int, int]], device, dtype) -> torch.Tensor:
    """Pixel centres of every level, normalised to [0, 1]: ``[S, 2]`` (x, y)."""
    refs = []
    for h, w in shapes:
        y, x = torch.meshgrid(
            (torch.arange(h, device=device, dtype=dtype) + 0.5) / h,
            (torch.arange(w, device=device, dtype=dtype) + 0.5) / w,
            indexing="ij",
        )
        refs.append(torch.stack([x.flatten(), y.flatten()], -1))
    return torch.cat(refs, 0)


class DeformablePixelDecoder(nn.Module):
    """Mask2Former's MSDeformAttnPixelDecoder: a deformable encoder on strides 8/16/32 (projected to
    ``dim`` with 1x1 conv + GroupNorm, sine + level embeddings), then an FPN step with the stride-4 map
    and a 1x1 conv to E_pixel."""

    def __init__(self, in_channels: list[int], dim: int, config: PixelDecoderConfig):
        super().__init__()
        self.dim = dim
        # coarse levels, lowest resolution first (res5, res4, res3)
        self.input_proj = nn.ModuleList()
        for c in reversed(in_channels[1:]):
            proj = nn.Sequential(nn.Conv2d(c, dim, 1), group_norm(dim))
            nn.init.xavier_uniform_(proj[0].weight, gain=1)
            nn.init.zeros_(proj[0].bias)
            self.input_proj.append(proj)
        self.level_embed = nn.Parameter(torch.randn(3, dim) * 0.02)
        self.layers = nn.ModuleList(
            DeformableEncoderLayer(dim, 3, config.heads, config.points, config.ffn) for _ in range(config.num_layers)
        )
        self.lateral = _conv_gn(in_channels[0], dim, 1, relu=False)
        self.output = _conv_gn(dim, dim, 3, relu=True)
        self.mask_proj = nn.Conv2d(dim, dim, 1)
        nn.init.kaiming_uniform_(self.mask_proj.weight, a=1)
        nn.init.zeros_(self.mask_proj.bias)

    def forward(self, feats: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor]:
        srcs, poss, shapes = [], [], []
        for lvl, (proj, x) in enumerate(zip(self.input_proj, reversed(feats[1:]))):
            y = proj(x)
            h, w = y.shape[-2:]
            shapes.append((h, w))
            srcs.append(y.flatten(2).transpose(1, 2))
            pos = sine_position_encoding(h, w, self.dim, y.device, y.dtype).flatten(2).transpose(1, 2)
            poss.append(pos + self.level_embed[lvl])
        src = torch.cat(srcs, 1)
        pos = torch.cat(poss, 1)
        ref = _reference_points(shapes, src.device, src.dtype)[None].expand(src.shape[0], -1, -1)
        for layer in self.layers:
            src = layer(src, pos, ref, shapes)
        outs, start = [], 0
        for h, w in shapes:
            outs.append(src[:, start:start + h * w].transpose(1, 2).reshape(src.shape[0], self.dim, h, w))
            start += h * w
        fine = feats[0]
        y = self.lateral(fine) + F.interpolate(outs[-1], size=fine.shape[-2:], mode="bilinear", align_corners=False)
        y = self.output(y)
        return outs, self.mask_proj(y)


class FPNPixelDecoder(nn.Module):
    """Convolutional FPN (Mask2Former's BasePixelDecoder): top-down lateral 1x1 + output 3x3 convs; the
    outputs at strides 32/16/8 feed the query decoder, a 3x3 conv of the stride-4 output gives E_pixel."""

    def __init__(self, in_channels: list[int], dim: int, config: PixelDecoderConfig):
        super().__init__()
        self.lateral = nn.ModuleList(_conv_gn(c, dim, 1, relu=False) for c in in_channels[:3])
        self.top = _conv_gn(in_channels[3], dim, 3, relu=True)
        self.output = nn.ModuleList(_conv_gn(dim, dim, 3, relu=True) for _ in in_channels[:3])
        self.mask_proj = nn.Conv2d(dim, dim, 3, padding=1)
        nn.init.xavier_uniform_(self.mask_proj.weight)
        nn.init.zeros_(self.mask_proj.bias)

    def forward(self, feats: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor]:
        y = self.top(feats[3])
        outs = [y]
        for i in (2, 1, 0):
            y = self.lateral[i](feats[i]) + F.interpolate(y, size=feats[i].shape[-2:], mode="nearest")
            y = self.output[i](y)
            outs.append(y)
        return outs[:3], self.mask_proj(outs[3])


def build_pixel_decoder(in_channels: list[int], dim: int, config: PixelDecoderConfig) -> nn.Module:
    cls = DeformablePixelDecoder if config.kind == "deformable" else FPNPixelDecoder
    return cls(in_channels, dim, config)
