"""Parts of the network kept in float32 under CPU bfloat16 autocast (``train --precision bf16``).

* Attention: under ``torch.autocast("cpu", dtype=torch.bfloat16)`` the attention kernels' backward on this
  project's CPU ran about 9x slower than in float32 (``_scaled_dot_product_flash_attention_for_cpu_backward``:
  3.6 ms against 0.4 ms per call, cpu preset at 128x96), cancelling what bfloat16 gains in the convolutions and
  linear layers.
* The pair head: a few thousand multiply-adds per pair, whose dual softmax in bfloat16 moved the correspondence
  loss of trained weights by 4% (benchmarks/bench_precision.py); in float32 it costs nothing measurable.
* The prediction heads (class, plane parameters, mask and depth embeddings and their dot products with the pixel
  embedding): trained from scratch for 100 steps with bfloat16 heads, the plane-parameter and planar-depth terms
  ran 3-13% above the float32 run on the same data from step 20 on; with float32 heads they stay within 0.5%
  over the first 40 steps (after that the two runs drift apart as any two runs do).

On other devices autocast is left to decide.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn


def cpu_float32(t: torch.Tensor):
    """A context with CPU autocast off when ``t`` is on the CPU and autocast is on (else a no-op)."""
    if t.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
        return torch.autocast("cpu", enabled=False)
    return contextlib.nullcontext()


def attend(attn: nn.MultiheadAttention, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, **kwargs):
    """``attn(query, key, value, **kwargs)``, in float32 under CPU autocast."""
    ctx = cpu_float32(query)
    if isinstance(ctx, contextlib.nullcontext):
        return attn(query, key, value, **kwargs)
    with ctx:
        return attn(query.float(), key.float(), value.float(), **kwargs)
