"""Parts of the network kept in float32 under bfloat16 autocast (``train --precision bf16``).

* Attention, on the CPU: under ``torch.autocast("cpu", dtype=torch.bfloat16)`` the attention kernels' backward on
  this project's CPU ran about 9x slower than in float32 (``_scaled_dot_product_flash_attention_for_cpu_backward``:
  3.6 ms against 0.4 ms per call, cpu preset at 128x96), cancelling what bfloat16 gains in the convolutions and
  linear layers. Other devices keep their bfloat16 attention kernels.
* The prediction heads (class, plane parameters, mask and depth embeddings and their dot products with the pixel
  embedding), on every device: trained from scratch for 100 steps with bfloat16 heads, the plane-parameter and
  planar-depth terms ran 3-13% above the float32 run on the same data from step 20 on; with float32 heads they
  stay within 0.5% over the first 40 steps, and later differ from it no more than a second float32 run does.
* The pair head, on every device: a few thousand multiply-adds per pair, in float32 at no measurable cost.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn


def float32_region(t: torch.Tensor, cpu_only: bool = False):
    """A context with autocast off for ``t``'s device while autocast is on there (else a no-op); with
    ``cpu_only`` only on the CPU."""
    kind = t.device.type
    if (not cpu_only or kind == "cpu") and torch.is_autocast_enabled(kind):
        return torch.autocast(kind, enabled=False)
    return contextlib.nullcontext()


def attend(attn: nn.MultiheadAttention, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, **kwargs):
    """``attn(query, key, value, **kwargs)``, in float32 under CPU autocast."""
    ctx = float32_region(query, cpu_only=True)
    if isinstance(ctx, contextlib.nullcontext):
        return attn(query, key, value, **kwargs)
    with ctx:
        return attn(query.float(), key.float(), value.float(), **kwargs)
