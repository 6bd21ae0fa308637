"""Mask2Former's masked-attention transformer decoder: N learnable plane queries attend to the three coarse
pixel-decoder maps in turn, each cross-attention restricted to the previous prediction's foreground mask."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from seqplanes.model.config import DecoderConfig
from seqplanes.model.pixel_decoder import sine_position_encoding
from seqplanes.model.precision import attend


class CrossAttentionLayer(nn.Module):
    """Post-norm ``tgt + attn(tgt + query_pos, memory + pos, memory, mask)``."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, tgt, memory, pos, query_pos, mask=None):
        out = attend(self.attn, tgt + query_pos, memory + pos, memory, attn_mask=mask, need_weights=False)[0]
        return self.norm(tgt + out)


class SelfAttentionLayer(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, tgt, query_pos):
        q = tgt + query_pos
        return self.norm(tgt + attend(self.attn, q, q, tgt, need_weights=False)[0])


class FFNLayer(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.linear1 = nn.Linear(dim, hidden)
        self.linear2 = nn.Linear(hidden, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, tgt):
        return self.norm(tgt + self.linear2(F.relu(self.linear1(tgt))))


def attention_mask(mask_logits: torch.Tensor, size: tuple[int, int], heads: int) -> torch.Tensor:
    """Boolean cross-attention mask ``[B * heads, N, h * w]`` (True = blocked) from mask logits
    ``[B, N, H, W]``: a query sees only where its resized mask probability is >= 0.5; a query whose mask is
    empty sees everything (otherwise its softmax has no support)."""
    m = F.interpolate(mask_logits.detach(), size=size, mode="bilinear", align_corners=False)
    blocked = (m.flatten(2).sigmoid() < 0.5)
    blocked = blocked & ~blocked.all(-1, keepdim=True)
    return blocked.repeat_interleave(heads, dim=0)


class MaskedAttentionDecoder(nn.Module):
    """``forward(multi_scale [3 x [B, C, h_l, w_l]] (stride 32, 16, 8), E_pixel [B, C, H/4, W/4], heads)``
    -> ``(E_plane [B, N, C], predictions)``: ``predictions`` is a list of ``num_layers + 1`` dicts from
    ``heads(normed queries, E_pixel)``, the first from the learned queries alone, the last final."""

    def __init__(self, dim: int, config: DecoderConfig):
        super().__init__()
        self.heads = config.heads
        self.num_levels = 3
        self.query_feat = nn.Embedding(config.num_queries, dim)
        self.query_embed = nn.Embedding(config.num_queries, dim)
        self.level_embed = nn.Embedding(self.num_levels, dim)
        self.cross = nn.ModuleList(CrossAttentionLayer(dim, config.heads) for _ in range(config.num_layers))
        self.self_attn = nn.ModuleList(SelfAttentionLayer(dim, config.heads) for _ in range(config.num_layers))
        self.ffn = nn.ModuleList(FFNLayer(dim, config.ffn) for _ in range(config.num_layers))
        self.norm = nn.LayerNorm(dim)

    def forward(
        self, multi_scale: list[torch.Tensor], pixel_embed: torch.Tensor,
        heads: Callable[[torch.Tensor, torch.Tensor], dict[str, torch.Tensor]],
    ) -> tuple[torch.Tensor, list[dict[str, torch.Tensor]]]:
        B, C = pixel_embed.shape[:2]
        srcs, poss, sizes = [], [], []
        for lvl, x in enumerate(multi_scale):
            h, w = x.shape[-2:]
            sizes.append((h, w))
            poss.append(sine_position_encoding(h, w, C, x.device, x.dtype).flatten(2).transpose(1, 2))
            srcs.append(x.flatten(2).transpose(1, 2) + self.level_embed.weight[lvl])
        # repeat, not expand: a view of a parameter made under no_grad claims requires_grad without a
        # grad_fn, which trips module hooks (e.g. torch's flop counter)
        query_pos = self.query_embed.weight.unsqueeze(0).repeat(B, 1, 1)
        out = self.query_feat.weight.unsqueeze(0).repeat(B, 1, 1)

        def predict(x, next_level):
            e_plane = self.norm(x)
            pred = heads(e_plane, pixel_embed)
            return e_plane, pred, attention_mask(pred["mask_logits"], sizes[next_level], self.heads)

        e_plane, pred, mask = predict(out, 0)
        predictions = [pred]
        for i in range(len(self.cross)):
            lvl = i % self.num_levels
            out = self.cross[i](out, srcs[lvl], poss[lvl], query_pos, mask)
            out = self.self_attn[i](out, query_pos)
            out = self.ffn[i](out)
            e_plane, pred, mask = predict(out, (i + 1) % self.num_levels)
            predictions.append(pred)
        return e_plane, predictions
