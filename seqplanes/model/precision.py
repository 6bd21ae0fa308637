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

bfloat16 pays only where the hardware computes in it: on a CPU without AMX or AVX-512 BF16 (an AVX2-only AMD EPYC,
session 11) autocast emulates it and a cpu-preset training step ran ~7x slower than in float32, so training's
``precision="auto"`` (the default) takes bfloat16 only where :func:`native_bf16` says so.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of native bfloat16 arithmetic


def native_bf16(device: str, cpuinfo: str | None = None) -> bool:
    """Whether ``device`` computes in bfloat16 natively: a CUDA device that supports it, or a CPU whose flags
    (``cpuinfo``, default ``/proc/cpuinfo``; none off Linux) include one of :data:`CPU_BF16_FLAGS`."""
    kind = str(device).split(":")[0]
    if kind == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if kind != "cpu":
        return False
    if cpuinfo is None:
        try:
            cpuinfo = open("/proc/cpuinfo").read()
        except OSError:
            return False
    flags = {f for line in cpuinfo.splitlines() if line.startswith("flags") for f in line.split(":", 1)[-1].split()}
    return any(f in flags for f in CPU_BF16_FLAGS)


def resolve_precision(precision: str, device: str, cpuinfo: str | None = None) -> str:
    """``"bf16"`` or ``"fp32"`` for a training ``precision`` of ``"auto"`` (bfloat16 where :func:`native_bf16`),
    the others unchanged."""
    if precision != "auto":
        return precision
    return "bf16" if native_bf16(device, cpuinfo) else "fp32"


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
