"""Mixed precision in training: the forward's autocast context and the outputs cast back to float32 for the losses
(the kernels' own precision rules are ``seqplanes.model.precision``'s); batches moved to the device."""

from __future__ import annotations

import torch


def to_device(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, list):
        return [to_device(v, device) for v in batch]
    return batch


def as_float32(outputs):
    """Network outputs with every floating tensor in float32 (autocast leaves some in bfloat16): the losses and
    the pose maths then run as in a float32 run."""
    if isinstance(outputs, torch.Tensor):
        return outputs.float() if outputs.is_floating_point() else outputs
    if isinstance(outputs, dict):
        return {k: as_float32(v) for k, v in outputs.items()}
    if isinstance(outputs, list):
        return [as_float32(v) for v in outputs]
    return outputs


def precision_autocast(device: str, precision: str):
    """The forward's autocast context: bfloat16 for ``precision == "bf16"``, a no-op for ``fp32``."""
    return torch.autocast(device.split(":")[0], dtype=torch.bfloat16, enabled=precision == "bf16")
