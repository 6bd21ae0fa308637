"""The inter-frame component of PlaneRecTR++ (paper sec. 4): plane-aware cross attention between the plane
embeddings of two views (dual-softmax correspondence C, bilinear V_a^T C V_b per head), then a pose MLP."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from seqplanes.geometry import pose_from_rt_torch, quat_to_matrix_torch
from seqplanes.model.config import PairHeadConfig
from seqplanes.model.heads import MLP
from seqplanes.model.precision import attend


def dual_softmax(scores: torch.Tensor) -> torch.Tensor:
    """``softmax over rows * softmax over columns`` of ``scores [..., N_a, N_b]`` (LoFTR's dual softmax):
    entry (m, n) is high only when n is m's best match and m is n's best match."""
    return scores.softmax(dim=-1) * scores.softmax(dim=-2)


def bilinear_pool(v_a: torch.Tensor, corr: torch.Tensor, v_b: torch.Tensor) -> torch.Tensor:
    """Per-head bilinear features ``V_a^T C V_b``: ``v_a [B, h, N_a, d]``, ``corr [B, h, N_a, N_b]``
    (or ``[B, 1, N_a, N_b]`` shared by all heads), ``v_b [B, h, N_b, d]`` -> ``[B, h, d, d]``."""
    return v_a.transpose(-1, -2) @ corr @ v_b


class CrossBlock(nn.Module):
    """One post-norm transformer block in which the queries of one view attend to those of the other."""

    def __init__(self, dim: int, heads: int, ffn: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = MLP([dim, ffn, dim])
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + attend(self.attn, x, other, other, need_weights=False)[0])
        return self.norm2(x + self.ffn(x))


class PlaneCrossAttention(nn.Module):
    """One direction i -> j of the plane-aware cross attention:
    ``C = dual_softmax(Q_i K_j^T / sqrt(C_qk))`` with Q, K unsplit (``qk_heads = 1``, or split for the
    ablation), and per V head the bilinear feature ``(v_i^h)^T C v_j^h`` (``d x d``, ``d = C / v_heads``)."""

    def __init__(self, dim: int, qk_heads: int, v_heads: int):
        super().__init__()
        self.qk_heads, self.v_heads = qk_heads, v_heads
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)

    def correspondence(self, e_i: torch.Tensor, e_j: torch.Tensor) -> torch.Tensor:
        """``[B, qk_heads, N_i, N_j]`` dual-softmax matrices."""
        B, N_i, C = e_i.shape
        h = self.qk_heads
        q = self.q(e_i).view(B, N_i, h, C // h).transpose(1, 2)
        k = self.k(e_j).view(B, e_j.shape[1], h, C // h).transpose(1, 2)
        return dual_softmax(q @ k.transpose(-1, -2) / math.sqrt(C // h))

    def forward(self, e_i: torch.Tensor, e_j: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (features ``[B, v_heads, d, d]``, C ``[B, qk_heads, N_i, N_j]``)."""
        B, _, C = e_i.shape
        corr = self.correspondence(e_i, e_j)
        v_i = self.v(e_i).view(B, -1, self.v_heads, C // self.v_heads).transpose(1, 2)
        v_j = self.v(e_j).view(B, -1, self.v_heads, C // self.v_heads).transpose(1, 2)
        return bilinear_pool(v_i, corr, v_j), corr


class PairHead(nn.Module):
    """``forward(E_plane_a [B, N, C], E_plane_b [B, N, C])`` -> dict with ``cam_a_from_cam_b [B, 4, 4]``,
    ``translation [B, 3]`` (metres), ``quaternion [B, 4]`` (xyzw, unit, ``w >= 0``) and ``corr [B, N, N]``
    (C of the a -> b direction, rows = queries of a; the mean over heads if Q/K are split).

    With ``cross_embed`` a learned per-query positional embedding is added and one cross-attention block
    (shared by both views) runs first, as in the authors' code. The two directions a -> b and b -> a have
    their own Q/K/V; their features are concatenated, layer-normalised (C sharpens from uniform towards a
    permutation during training, which changes the feature scale by ~sqrt(N)) and regressed by the MLP.
    The last layer starts near zero with the bias of the identity pose, so training starts at ``T = I``.
    """

    def __init__(self, dim: int, num_queries: int, config: PairHeadConfig):
        super().__init__()
        self.config = config
        if config.cross_embed:
            self.query_pos = nn.Parameter(torch.randn(num_queries, dim) * 0.02)
            self.cross = CrossBlock(dim, config.v_heads, 2 * dim)
        self.attn_ab = PlaneCrossAttention(dim, config.qk_heads, config.v_heads)
        self.attn_ba = PlaneCrossAttention(dim, config.qk_heads, config.v_heads)
        d = dim // config.v_heads
        feat = 2 * config.v_heads * d * d
        self.norm = nn.LayerNorm(feat)
        self.mlp = MLP([feat, *config.mlp_hidden, 7])
        last = self.mlp.layers[-1]
        nn.init.normal_(last.weight, std=1e-3)
        with torch.no_grad():
            last.bias.copy_(torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))

    def forward(self, e_a: torch.Tensor, e_b: torch.Tensor) -> dict[str, torch.Tensor]:
        if self.config.cross_embed:
            x_a, x_b = e_a + self.query_pos, e_b + self.query_pos
            e_a, e_b = self.cross(x_a, x_b), self.cross(x_b, x_a)
        f_ab, corr_ab = self.attn_ab(e_a, e_b)
        f_ba, _ = self.attn_ba(e_b, e_a)
        feat = self.norm(torch.cat([f_ab.flatten(1), f_ba.flatten(1)], dim=1))
        out = self.mlp(feat)
        t, q = out[:, :3], F.normalize(out[:, 3:], dim=-1)
        q = torch.where(q[:, 3:4] < 0, -q, q)  # CONVENTIONS: report w >= 0 (q and -q are the same rotation)
        return {
            "cam_a_from_cam_b": pose_from_rt_torch(quat_to_matrix_torch(q), t),
            "translation": t,
            "quaternion": q,
            "corr": corr_ab.mean(1),
        }
