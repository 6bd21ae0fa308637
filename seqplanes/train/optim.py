"""The optimiser (AdamW in four parameter groups) and the learning-rate schedule (warm-up, then step decay)."""

from __future__ import annotations

import torch

from seqplanes.train.config import TrainConfig


def build_optimizer(network: torch.nn.Module, config: TrainConfig) -> torch.optim.AdamW:
    """AdamW with four groups: backbone / rest x decayed / not decayed (norms, biases and embeddings get no
    weight decay, as in Mask2Former); the backbone's learning rate is ``lr * backbone_lr_mult``."""
    no_decay = set()
    for mname, module in network.named_modules():
        if isinstance(module, torch.nn.Embedding):
            no_decay.add(f"{mname}.weight" if mname else "weight")
    groups: dict[tuple[bool, bool], list] = {}
    for name, p in network.named_parameters():
        if not p.requires_grad:
            continue
        key = (name.startswith("backbone."), p.ndim <= 1 or name in no_decay)
        groups.setdefault(key, []).append(p)
    param_groups = []
    for (is_backbone, is_nodecay), params in sorted(groups.items()):
        param_groups.append({
            "params": params,
            "lr": config.lr * (config.backbone_lr_mult if is_backbone else 1.0),
            "weight_decay": 0.0 if is_nodecay else config.weight_decay,
        })
    # fused: one kernel per parameter group, 3x faster here than foreach or torch's CPU default, a per-tensor loop
    # (cpu preset: 14.9 / 44.6 / 46.6 ms per step, benchmarks/bench_optimizer.py); foreach where no fused kernel is
    try:
        return torch.optim.AdamW(param_groups, lr=config.lr, weight_decay=config.weight_decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(param_groups, lr=config.lr, weight_decay=config.weight_decay, foreach=True)


def lr_factor(step: int, config: TrainConfig) -> float:
    """Learning-rate multiplier after ``step`` optimizer steps: linear warm-up, then step decay."""
    f = 1.0
    if config.warmup_steps > 0 and step < config.warmup_steps:
        a = step / config.warmup_steps
        f = config.warmup_factor * (1 - a) + a
    for frac in config.decay_at:
        if step >= int(frac * config.steps):
            f *= config.decay_gamma
    return f
