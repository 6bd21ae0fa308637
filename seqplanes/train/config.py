"""The configuration of a training run (``TrainConfig``, stored in ``run.json``) and the names its fields take."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Literal, get_args

from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.train.augment import PHOTOMETRIC_PRESETS
from seqplanes.train.losses import LossConfig
from seqplanes.train.matcher import MatchCosts

Phase = Literal["mono", "pair"]  # phase 1 (single frames) or phase 2 (pairs)
Precision = Literal["auto", "fp32", "bf16"]  # auto: bf16 where the device computes in it
Source = Literal["synth", "folder", "dataset"]  # where DataSpec's samples come from
PairMode = Literal["sparse", "video", "mix"]  # synthetic pair sampling (mix: a video fraction of the rooms)
PHASES: tuple[str, ...] = get_args(Phase)
PRECISIONS: tuple[str, ...] = get_args(Precision)
SOURCES: tuple[str, ...] = get_args(Source)
PAIR_MODES: tuple[str, ...] = get_args(PairMode)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run besides the model and the data (stored in ``run.json``)."""

    phase: Phase = "mono"  # "mono" (phase 1, frames) or "pair" (phase 2, pairs)
    steps: int = 1000  # optimizer steps in total (a resumed run continues up to this)
    batch: int = 8  # frames (mono) or pairs (pair) per step and per rank
    lr: float = 1e-4
    weight_decay: float = 0.05
    backbone_lr_mult: float = 0.1
    warmup_steps: int = 100  # linear warm-up from warmup_factor * lr
    warmup_factor: float = 0.01
    decay_at: tuple[float, ...] = (0.8, 0.95)  # step decay at these fractions of ``steps``
    decay_gamma: float = 0.1
    clip_norm: float = 0.01  # full-model gradient L2 clipping (Mask2Former's released value); 0 = off
    seed: int = 0
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    log_every: int = 10
    workers: int = 0  # DataLoader worker processes
    geometric_aug: bool = True  # mono phase only (pairs are never flipped or cropped)
    photometric_aug: bool = False
    photometric_preset: str = "default"  # PhotometricAugment.preset: "default" or "strong" (domain randomisation)
    # "bf16": the forward under bfloat16 autocast (model/precision.py keeps attention on the CPU, the heads and the
    # pair head float32; losses, gradients and optimiser are float32). Measured on the cpu preset, 128x96, one
    # thread: 1.12x faster per step (CPU time, interleaved in one process); trained 100 steps from scratch, the
    # held-out loss is within the spread of two float32 runs; a one-pair overfit reaches the same IoUs and
    # rotation error (0.11 deg) at an 8% higher loss floor. "fp32": no autocast. "auto" (the default): bf16 where
    # the device computes in it (model.precision.native_bf16; ~7x slower than fp32 where it is emulated), resolved
    # when training starts and recorded resolved in run.json.
    precision: Precision = "auto"
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self):
        object.__setattr__(self, "decay_at", tuple(float(v) for v in self.decay_at))
        if self.phase not in PHASES:
            raise InputError(f"phase must be one of {PHASES}, got {self.phase!r}")
        for name in ("steps", "batch", "checkpoint_every", "log_every"):
            validate.integer(getattr(self, name), f"`{name}`", low=1)
        for name in ("workers", "warmup_steps", "seed", "keep_checkpoints"):
            validate.integer(getattr(self, name), f"`{name}`", low=0)
        validate.number(self.lr, "`lr`", low=0.0, low_open=True)
        for name in ("weight_decay", "backbone_lr_mult", "clip_norm"):
            validate.number(getattr(self, name), f"`{name}`", low=0.0)
        for name, value in (("warmup_factor", self.warmup_factor), ("decay_gamma", self.decay_gamma),
                            *(("decay_at", v) for v in self.decay_at)):
            validate.number(value, name, low=0.0, high=1.0, low_open=True)
        if self.photometric_preset not in PHOTOMETRIC_PRESETS:
            raise InputError(f"`photometric_preset` must be one of {', '.join(PHOTOMETRIC_PRESETS)}, "
                             f"got {self.photometric_preset!r}")
        if self.precision not in PRECISIONS:
            raise InputError(f"`precision` must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")

    @classmethod
    def for_phase(cls, phase: str, **kw) -> TrainConfig:
        """Phase defaults: mono = geometric augmentation; pair = photometric only (REFERENCE.md "Training")."""
        base = {"geometric_aug": phase == "mono", "photometric_aug": phase == "pair"}
        base.update(kw)
        return cls(phase=phase, **base)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        d.setdefault("precision", "fp32")  # runs from before the option trained in float32
        loss = dict(d.pop("loss", {}))
        match = MatchCosts(**loss.pop("match", {}))
        return cls(**d, loss=LossConfig(**loss, match=match))
