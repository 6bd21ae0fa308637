"""The training loop: phase 1 (monocular) or phase 2 (pairs), AdamW with warm-up and step decay, checkpoints that
resume exactly, a JSON-lines metrics log, and DistributedDataParallel under ``torchrun``.

Every random draw (data order, augmentation, loss point sampling) is a function of (seed, step, rank), so a run
killed and resumed from its last checkpoint repeats exactly what an uninterrupted run would have done.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import pickle
import random
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.geometry import rotation_error_deg
from seqplanes.io.atomic import check_writable_dir, write_json_atomic
from seqplanes.model.precision import resolve_precision
from seqplanes.model.weights import FALLBACK_INPUT_SIZE
from seqplanes.progress import Progress, no_progress
from seqplanes.train.augment import PHOTOMETRIC_PRESETS, GeometricAugment, PhotometricAugment
from seqplanes.train.losses import Criterion, LossConfig, pose_from_prediction
from seqplanes.train.matcher import MatchCosts

log = logging.getLogger("seqplanes.train")

Phase = Literal["mono", "pair"]  # phase 1 (single frames) or phase 2 (pairs)
Precision = Literal["auto", "fp32", "bf16"]  # auto: bf16 where the device computes in it
Source = Literal["synth", "folder", "dataset"]  # where DataSpec's samples come from
PairMode = Literal["sparse", "video", "mix"]  # synthetic pair sampling (mix: a video fraction of the rooms)
PHASES: tuple[str, ...] = get_args(Phase)
PRECISIONS: tuple[str, ...] = get_args(Precision)
SOURCES: tuple[str, ...] = get_args(Source)
PAIR_MODES: tuple[str, ...] = get_args(PairMode)
CHECKPOINTS = "checkpoints"
WEIGHTS_FILE = "weights.safetensors"
STATE_FILE = "state.pt"
METRICS_FILE = "metrics.jsonl"
RUN_FILE = "run.json"
SUMMARY_FILE = "summary.json"


# --------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------------
# data: a deterministic, resumable, sharded stream of (index, augmentation seed)
# --------------------------------------------------------------------------------------------------


class StepSampler(Sampler):
    """Yields ``(dataset index, augmentation seed)`` for global steps ``start_step .. steps-1`` of one rank.

    Global position ``pos = step * batch * world + rank * batch + j`` walks an endless sequence of per-epoch
    permutations of the dataset (epoch ``e`` shuffled with seed ``(seed, e)``), so ranks see disjoint shards and a
    resumed run continues exactly where the checkpoint was taken. With ``block > 1`` whole blocks of ``block``
    consecutive indices are shuffled (the synthetic datasets share one room between consecutive indices and
    cache it, so this keeps generation fast). With ``positions`` the global position itself is yielded in place of
    a dataset index (for datasets that map positions to samples themselves, like ``train.data.ShardedPairs``).
    """

    def __init__(self, size: int, batch: int, steps: int, start_step: int = 0, rank: int = 0, world: int = 1,
                 seed: int = 0, shuffle: bool = True, block: int = 1, positions: bool = False):
        if size < 1:
            raise InputError("the training set is empty; check `data` / `synth_seed` and `num`")
        self.size, self.batch, self.steps, self.start = size, batch, steps, start_step
        self.rank, self.world, self.seed, self.shuffle = rank, world, seed, shuffle
        self.block = max(1, int(block))
        self.positions = bool(positions)

    def __len__(self) -> int:
        return max(self.steps - self.start, 0) * self.batch

    def _perm(self, epoch: int) -> torch.Tensor:
        if not self.shuffle:
            return torch.arange(self.size)
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        nb = -(-self.size // self.block)
        blocks = torch.randperm(nb, generator=g)
        order = (blocks[:, None] * self.block + torch.arange(self.block)[None]).flatten()
        return order[order < self.size]

    def __iter__(self):
        epoch, perm = -1, None
        per_step = self.batch * self.world
        for step in range(self.start, self.steps):
            for j in range(self.batch):
                pos = step * per_step + self.rank * self.batch + j
                if self.positions:
                    yield pos, (self.seed * 7_919 + 1) * 1_000_000_007 + pos
                    continue
                e, i = divmod(pos, self.size)
                if e != epoch:
                    epoch, perm = e, self._perm(e)
                yield int(perm[i]), (self.seed * 7_919 + 1) * 1_000_000_007 + pos


class AugmentedDataset(Dataset):
    """Applies the phase's augmentation to samples of ``base`` with a generator seeded per sample."""

    def __init__(self, base: Dataset, phase: str, geometric: GeometricAugment | None,
                 photometric: PhotometricAugment | None):
        self.base, self.phase = base, phase
        self.geometric, self.photometric = geometric, photometric

    def __len__(self) -> int:
        return len(self.base)

    def _frame(self, frame: dict, g: torch.Generator) -> dict:
        if self.geometric is not None:
            frame = self.geometric(frame, g)
        if self.photometric is not None:
            frame = dict(frame, image=self.photometric(frame["image"], g))
        return frame

    def __getitem__(self, item):
        index, seed = item
        sample = self.base[index]
        g = torch.Generator().manual_seed(int(seed) % (2**63))
        if self.phase == "mono":
            return self._frame(sample, g)
        # pairs: photometric only, each view on its own draw; geometry (and so corr) stays as given
        out = dict(sample)
        if self.photometric is not None:
            for view in ("a", "b"):
                out[view] = dict(sample[view], image=self.photometric(sample[view]["image"], g))
        return out


# --------------------------------------------------------------------------------------------------
# distributed helpers
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str = "cpu") -> DistInfo:
    """Join the ``torchrun`` process group when ``WORLD_SIZE > 1`` (gloo on CPU, nccl on CUDA); else single process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def _any_each(flags: tuple[bool, ...], dist_info: DistInfo) -> tuple[bool, ...]:
    """For each flag, whether it holds on any rank (one all-reduce for all of them)."""
    if dist_info.world == 1:
        return tuple(flags)
    import torch.distributed as dist

    t = torch.tensor([int(f) for f in flags], dtype=torch.int64)
    if dist.get_backend() == "nccl":
        t = t.cuda()
    dist.all_reduce(t)
    return tuple(bool(v) for v in t.tolist())


def _barrier(dist_info: DistInfo) -> None:
    if dist_info.world > 1:
        import torch.distributed as dist

        dist.barrier()


# --------------------------------------------------------------------------------------------------
# optimiser and schedule
# --------------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------------
# checkpoints
# --------------------------------------------------------------------------------------------------


def checkpoint_dirs(run_dir: str | os.PathLike) -> list[Path]:
    """Complete checkpoints of a run, oldest first (a checkpoint folder appears only once fully written)."""
    root = Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    dirs = [d for d in root.glob("step_*") if (d / WEIGHTS_FILE).is_file() and (d / STATE_FILE).is_file()]
    return sorted(dirs, key=lambda d: int(d.name.split("_")[1]))


def save_checkpoint(run_dir: Path, network: torch.nn.Module, optimizer, scheduler, state: dict,
                    keep: int = 2) -> Path:
    """Write ``checkpoints/step_XXXXXXXX/{weights.safetensors, state.pt}`` atomically (temp folder, rename)."""
    from seqplanes.model import weights

    root = run_dir / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{state['step']:08d}"
    tmp = root / f".{final.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    weights.save(network, tmp / WEIGHTS_FILE, {"step": str(state["step"]), "phase": state["train"]["phase"]})
    # plain dicts and tensors only, so torch.load(weights_only=True) reads it back
    torch.save({**state, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "rng": _rng_state()}, tmp / STATE_FILE)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in checkpoint_dirs(run_dir)[:-keep] if keep > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


_STATE_KEYS = ("step", "elapsed", "train", "optimizer", "scheduler", "rng")


def _one_line(error, limit: int = 160) -> str:
    """An exception's text for a one-line message: line breaks escaped (a key of a damaged file may hold them)."""
    return str(error).replace("\r", "\\r").replace("\n", "\\n")[:limit]


def load_state(checkpoint: Path) -> dict:
    """A checkpoint's ``state.pt`` (tensors and plain containers only: never unpickles code), checked for the keys
    and types :func:`save_checkpoint` writes; ``InputError`` naming the file when it is unreadable, cut short or not
    one of ours."""
    path = checkpoint / STATE_FILE
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise InputError(f"{path} holds Python objects other than tensors and plain containers: not a seqplanes "
                         "checkpoint state (refused: unpickling it could run code)") from None
    except Exception as e:  # noqa: BLE001 - torch's reader fails in many ways on a damaged or foreign file
        reason = _one_line(e, 120) if str(e) else type(e).__name__
        raise InputError(f"{path} cannot be read ({reason}): it is cut short, damaged or not a seqplanes "
                         "checkpoint state") from None
    problem = _state_problem(state, checkpoint)
    if problem:
        raise InputError(f"{path} is not a seqplanes checkpoint state ({problem})")
    return state


def _state_problem(state, checkpoint: Path) -> str | None:
    """What is wrong with a loaded ``state.pt`` (None: nothing)."""
    if not isinstance(state, dict):
        return f"a {type(state).__name__}, not a dict"
    missing = [k for k in _STATE_KEYS if k not in state]
    if missing:
        return f"no {', '.join(map(repr, missing))}"
    step, elapsed = state["step"], state["elapsed"]
    if not isinstance(step, int) or isinstance(step, bool) or f"step_{step:08d}" != checkpoint.name:
        return f"step {step!r} is not its folder's {checkpoint.name}"
    if not isinstance(elapsed, int | float) or not 0 <= elapsed < float("inf"):
        return f"elapsed {elapsed!r} is not a time"
    if not all(isinstance(state[k], dict) for k in ("train", "optimizer", "scheduler", "rng")):
        return "train, optimizer, scheduler and rng must be dicts"
    rng = state["rng"]
    if not (isinstance(rng.get("torch"), torch.Tensor) and isinstance(rng.get("python"), tuple | list)
            and isinstance(rng.get("numpy"), dict)):
        return "its random-number state is not torch / python / numpy"
    return None


def _rng_state() -> dict:
    # the legacy global numpy RNG is what third-party code may draw from; save it so resumes are exact
    np_state = np.random.get_state()  # noqa: NPY002
    return {
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
        "numpy": {"key": torch.as_tensor(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
    }


def _set_rng_state(rng: dict) -> None:
    torch.set_rng_state(rng["torch"])
    py = rng["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = rng["numpy"]
    np.random.set_state(  # noqa: NPY002
        ("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )


def read_metrics(run_dir: str | os.PathLike) -> list[dict]:
    """The records of a run's ``metrics.jsonl`` (oldest first; a last line cut by a kill is skipped);
    ``InputError`` naming the file when any other line is not a record (the file is damaged or not ours)."""
    path = Path(run_dir) / METRICS_FILE
    return [row for _, row in _metrics_records(path)]


def _metrics_records(path: Path) -> list[tuple[bytes, dict]]:
    """``(line, record)`` of each complete line of ``path`` (a JSON object with an integer ``step``)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as e:
        raise InputError(f"{path} cannot be read ({e.strerror})") from None
    lines = data.rstrip(b"\0").split(b"\n")  # trailing NULs: what a crash can leave after the last write
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        row = _metrics_row(line)
        if row is None:
            if n == len(lines) and line.startswith(b"{") and _utf8(line):
                continue  # the last line, cut by a kill while it was written
            raise InputError(f"{path} line {n} is not a metrics record (a JSON object with a step): the file is "
                             "damaged or not a seqplanes metrics log; restore it or start a new run")
        out.append((line, row))
    return out


def _metrics_row(line: bytes) -> dict | None:
    try:
        row = json.loads(line.decode("utf-8"))
    except (ValueError, RecursionError):
        return None
    ok = isinstance(row, dict) and isinstance(row.get("step"), int) and not isinstance(row.get("step"), bool)
    return row if ok else None


def _utf8(data: bytes) -> bool:
    try:
        data.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop log lines written after the checkpoint we resume from (they will be recomputed)."""
    if not path.exists():
        return
    kept = [line for line, row in _metrics_records(path) if row["step"] <= step]
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(b"".join(line + b"\n" for line in kept))
    os.replace(tmp, path)


def _last_metrics(run_dir: Path, step: int) -> dict:
    """The last record of the run's log at or before ``step`` (empty when there is none)."""
    rows = [r for r in read_metrics(run_dir) if r["step"] <= step]
    return rows[-1] if rows else {}


# --------------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------------


def _to(batch, device):
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    if isinstance(batch, list):
        return [_to(v, device) for v in batch]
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


def _weights_metadata(step: int, phase: str, run_info: dict | None) -> dict:
    """Metadata of a trained weights file: step, phase and the training resolution (the predictor's default)."""
    meta = {"step": str(step), "phase": phase}
    size = ((run_info or {}).get("data") or {}).get("size")
    if size:
        meta["input_size"] = f"{int(size[0])}x{int(size[1])}"
    return meta


# what a run folder holds; a new run goes only into a folder with nothing else (a crashed start leaves run.json;
# the default shard store of --reuse, <run>/shards, is made before the run's own files)
_RUN_CONTENTS = {RUN_FILE, METRICS_FILE, SUMMARY_FILE, WEIGHTS_FILE, CHECKPOINTS, "shards"}


def check_new_run_dir(run_dir: str | os.PathLike) -> None:
    """A new run's folder must not exist, be empty, or hold only a run that never logged a step; ``InputError``
    for an earlier run (resume it) or a folder of other files (they would be mixed in)."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise InputError(f"{run_dir} is a file; choose a new folder for `out`")
    if (run_dir / METRICS_FILE).exists():
        raise InputError(f"{run_dir} already holds a training run; pass `resume` {run_dir} or choose a new `out`")
    others = sorted(p.name for p in run_dir.iterdir() if p.name not in _RUN_CONTENTS) if run_dir.is_dir() else []
    if others:
        raise InputError(f"{run_dir} is not empty and not a seqplanes run folder (it holds {', '.join(others[:3])}"
                         f"{' ...' if len(others) > 3 else ''}); choose a new or empty folder for `out`")


def train(
    network: torch.nn.Module,
    dataset: Dataset,
    config: TrainConfig,
    run_dir: str | os.PathLike,
    *,
    collate: Callable,
    resume: bool = False,
    max_minutes: float | None = None,
    device: str = "cpu",
    dist_info: DistInfo | None = None,
    run_info: dict | None = None,
    progress: Progress = no_progress,
) -> dict:
    """Train ``network`` on ``dataset`` (frame samples for ``mono``, pair samples for ``pair``) into ``run_dir``.

    Writes (rank 0 only) ``run.json`` (configs and ``run_info``), ``metrics.jsonl`` (one JSON object per logged
    step: ``step``, ``time`` (training seconds so far), ``lr``, ``images_per_s``, each loss term, ``total``, and
    window means of the seconds per step spent waiting for data (``data_s``), in the forward (``forward_s``), the
    losses and matching (``loss_s``), the backward (``backward_s``, with DDP's gradient all-reduce) and the
    clip + optimiser step (``optim_s``), ``cpu_s`` (CPU seconds per step of this process, its threads included:
    on a shared machine what the step cost, where the wall-clock figures also hold the waits for a core), and, for
    pairs, ``rot_err_deg``),
    checkpoints every ``config.checkpoint_every`` steps, and ``weights.safetensors`` at the end.
    With ``resume``, the latest checkpoint of ``run_dir`` restores weights, optimiser, schedule, step and RNG state.
    ``max_minutes`` stops cleanly (final checkpoint) after that much wall time in this call.
    A dataset with ``positional = True`` (``train.data.ShardedPairs``) gets global sample positions, and rank 0
    starts its shard producer for the positions this call will use (stopped on return).
    ``progress(iterable, desc=, total=)`` wraps the step loop; if what it returns has ``set_postfix`` (tqdm),
    loss terms and images/s are shown there.

    Returns (and writes to ``summary.json``) ``{"step", "stopped_early", "last": last logged metrics,
    "checkpoint": path, "wall_s", "world_size", "weights_sha256": one per rank, "ranks_identical"}``.
    """
    dist_info = dist_info or DistInfo()
    run_dir = Path(run_dir)
    if max_minutes is not None:
        validate.number(max_minutes, "`max_minutes`", low=0.0, low_open=True)
    t_start = time.perf_counter()
    config = dataclasses.replace(config, precision=resolve_precision(config.precision, device))
    network.to(device)
    optimizer = build_optimizer(network, config)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, config))
    if resume:
        start_step, elapsed_before = _resume(run_dir, network, optimizer, scheduler, dist_info)
    else:
        start_step, elapsed_before = 0, 0.0
        if dist_info.is_main:
            check_new_run_dir(run_dir)
    if dist_info.is_main:
        _write_run_info(run_dir, config, network, run_info)
    _barrier(dist_info)

    model = _parallel_model(network, config, device, dist_info)
    model.train()
    criterion = Criterion(config.loss)
    loader = _data_loader(dataset, config, collate=collate, start_step=start_step, dist_info=dist_info)
    images_per_step = config.batch * (2 if config.phase == "pair" else 1) * dist_info.world
    producer = _shard_producer(dataset, config, start_step, dist_info)
    _barrier(dist_info)
    try:
        return _loop(network=network, model=model, config=config, run_dir=run_dir, loader=loader,
                     optimizer=optimizer, scheduler=scheduler, criterion=criterion, device=device,
                     dist_info=dist_info, run_info=run_info, progress=progress, max_minutes=max_minutes,
                     start_step=start_step, elapsed_before=elapsed_before, t_start=t_start,
                     images_per_step=images_per_step)
    finally:
        if producer is not None:
            producer.stop()


def _resume(run_dir: Path, network: torch.nn.Module, optimizer, scheduler, dist_info: DistInfo) -> tuple[int, float]:
    """Restore weights, optimiser, schedule and RNG state from the newest checkpoint of ``run_dir`` that reads
    whole (a newer one that does not, e.g. cut short by a full disk, is named in a warning and passed over; metrics
    after the one used are dropped); ``(step, training seconds so far)``."""
    ckpts = checkpoint_dirs(run_dir)
    if not ckpts:
        raise InputError(f"`resume` {run_dir}: no complete checkpoint under {run_dir / CHECKPOINTS}")
    errors = []
    for ckpt in reversed(ckpts):
        try:
            state = _restore(ckpt, network, optimizer, scheduler)
            break
        except InputError as e:
            errors.append(e)
    else:
        older = f" (nor can the {len(ckpts) - 1} older ones)" if len(ckpts) > 1 else ""
        raise InputError(f"`resume` {run_dir}: {errors[0]}{older}") from None
    for e in errors:
        log.warning("passed over a checkpoint that cannot be used: %s", e)
    if errors:
        log.warning("resuming from the newest checkpoint that reads whole, %s", ckpt.name)
    start_step, elapsed_before = int(state["step"]), float(state["elapsed"])
    if dist_info.is_main:
        _truncate_metrics(run_dir / METRICS_FILE, start_step)
    log.info("resumed %s at step %d", ckpt, start_step)
    return start_step, elapsed_before


def _restore(ckpt: Path, network: torch.nn.Module, optimizer, scheduler) -> dict:
    """Load checkpoint ``ckpt`` into the network, optimiser, schedule and RNGs (both files read and checked first;
    one that fails while it is applied leaves an older checkpoint to overwrite it all); its state. ``InputError``
    naming the file that does not fit."""
    from seqplanes.model import weights

    loaded = weights.load(ckpt / WEIGHTS_FILE)
    if loaded.config != getattr(network, "config", loaded.config):
        raise InputError(f"{ckpt / WEIGHTS_FILE}: the checkpoint's model config differs from this run's")
    state = load_state(ckpt)
    try:
        network.load_state_dict(loaded.state_dict(), strict=True)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        _set_rng_state(state["rng"])
        _check_optimizer_state(optimizer)
    except (ValueError, TypeError, KeyError, IndexError, RuntimeError, AttributeError) as e:
        raise InputError(f"{ckpt / STATE_FILE} does not fit this run ({_one_line(e)})") from None
    return state


def _check_optimizer_state(optimizer) -> None:
    """``ValueError`` when a loaded moment does not have its parameter's shape (torch checks only the groups)."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            for name, t in optimizer.state.get(p, {}).items():
                if isinstance(t, torch.Tensor) and t.ndim and t.shape != p.shape:
                    raise ValueError(f"optimizer {name} of shape {tuple(t.shape)} for a {tuple(p.shape)} parameter")


def _write_run_info(run_dir: Path, config: TrainConfig, network: torch.nn.Module, run_info: dict | None) -> None:
    """``run.json``: the training and model configs and ``run_info``."""
    check_writable_dir(run_dir / RUN_FILE, "run folder")
    info = {"train": config.to_dict(), "model": network.config.to_dict(), **(run_info or {})}
    write_json_atomic(run_dir / RUN_FILE, info)


def _parallel_model(network: torch.nn.Module, config: TrainConfig, device: str,
                    dist_info: DistInfo) -> torch.nn.Module:
    """``network`` itself, or wrapped in DDP when several ranks train."""
    if dist_info.world <= 1:
        return network
    from torch.nn.parallel import DistributedDataParallel

    # phase 1 never uses the pair head: DDP must then look for unused parameters
    return DistributedDataParallel(
        network, device_ids=[dist_info.local_rank] if device.startswith("cuda") else None,
        find_unused_parameters=config.phase == "mono",
    )


def _data_loader(dataset: Dataset, config: TrainConfig, *, collate: Callable, start_step: int,
                 dist_info: DistInfo) -> DataLoader:
    """Augmented batches of this rank for steps ``start_step ..`` (``StepSampler``: resumable, rooms in blocks)."""
    geometric = GeometricAugment() if config.geometric_aug and config.phase == "mono" else None
    photometric = PhotometricAugment.preset(config.photometric_preset) if config.photometric_aug else None
    data = AugmentedDataset(dataset, config.phase, geometric, photometric)
    sampler = StepSampler(len(dataset), config.batch, config.steps, start_step, dist_info.rank, dist_info.world,
                          config.seed, block=getattr(dataset, "views_per_room", 1),
                          positions=getattr(dataset, "positional", False))
    return DataLoader(data, batch_size=config.batch, sampler=sampler, collate_fn=collate,
                      num_workers=config.workers, persistent_workers=False,
                      prefetch_factor=2 if config.workers else None)


def _shard_producer(dataset: Dataset, config: TrainConfig, start_step: int, dist_info: DistInfo):
    """Rank 0 of a run on a positional dataset (shards) starts the producer of the positions still to come;
    None otherwise."""
    if not (getattr(dataset, "positional", False) and dist_info.is_main and start_step < config.steps):
        return None
    from seqplanes.train.data import start_producer

    per_step = config.batch * dist_info.world
    return start_producer(dataset, start_step * per_step, config.steps * per_step - 1)


def _loop(*, network, model, config, run_dir, loader, optimizer, scheduler, criterion, device, dist_info,
          run_info, progress, max_minutes, start_step, elapsed_before, t_start, images_per_step) -> dict:
    """The step loop of :func:`train` (its state set up there)."""
    window: dict[str, float] = {}
    window_n, window_t0, window_cpu0 = 0, time.perf_counter(), time.process_time()
    last: dict = {}
    step = start_step
    stopped_early = False
    checkpoint = None
    bar = progress(range(start_step, config.steps), desc=f"train ({config.phase})",
                   total=config.steps - start_step)
    batches = iter(loader)

    def state_dict_now() -> dict:
        return {"step": step, "elapsed": elapsed_before + time.perf_counter() - t_start, "train": config.to_dict()}

    def clock(name: str, since: float) -> float:
        now = time.perf_counter()
        window[name] = window.get(name, 0.0) + now - since
        return now

    for _ in bar:
        t = time.perf_counter()
        batch = _to(next(batches), device)
        t = clock("data_s", t)
        gen = torch.Generator().manual_seed((config.seed * 1_000_003 + step) * 64 + dist_info.rank)
        with precision_autocast(device, config.precision):
            if config.phase == "mono":
                out = model(batch["image"], batch["K"])
            else:
                a, b = batch["a"], batch["b"]
                out = model(a["image"], a["K"], b["image"], b["K"])
        out = as_float32(out)
        t = clock("forward_s", t)
        terms = criterion.frames(out, batch, gen) if config.phase == "mono" else criterion.pairs(out, batch, gen)
        t = clock("loss_s", t)
        optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        t = clock("backward_s", t)
        if config.clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(network.parameters(), config.clip_norm)
        optimizer.step()
        scheduler.step()
        clock("optim_s", t)
        step += 1

        for k, v in terms.items():
            window[k] = window.get(k, 0.0) + float(v.detach())
        if config.phase == "pair":
            window["rot_err_deg"] = window.get("rot_err_deg", 0.0) + _rotation_error_deg(out, batch)
        window_n += 1

        over_time = max_minutes is not None and (time.perf_counter() - t_start) > 60.0 * max_minutes
        loss = float(terms["total"].detach())
        over_time, diverged = _any_each((over_time, not bool(np.isfinite(loss))), dist_info)
        if diverged:  # before anything of this step is logged or saved
            _close(bar)
            raise _diverged(run_dir, step, f"the loss is {loss}", dist_info)
        stop = over_time and step < config.steps
        do_ckpt = step % config.checkpoint_every == 0 or step == config.steps or stop
        if step % config.log_every == 0 or do_ckpt:
            dt = max(time.perf_counter() - window_t0, 1e-9)
            last = {"step": step, "time": round(elapsed_before + time.perf_counter() - t_start, 3),
                    "lr": max(g["lr"] for g in optimizer.param_groups),
                    "images_per_s": round(images_per_step * window_n / dt, 3),
                    "cpu_s": (time.process_time() - window_cpu0) / window_n,
                    **{k: v / window_n for k, v in window.items()}}
            if dist_info.is_main:
                with open(run_dir / METRICS_FILE, "a") as fh:
                    fh.write(json.dumps(last) + "\n")
            if hasattr(bar, "set_postfix"):
                bar.set_postfix({k: f"{v:.3g}" for k, v in last.items()
                                 if k in ("total", "pose_r", "mask_dice", "images_per_s", "rot_err_deg")})
            window, window_n, window_t0, window_cpu0 = {}, 0, time.perf_counter(), time.process_time()
        if do_ckpt:
            if not _finite_weights(network):  # every rank holds the same weights: all stop here together
                _close(bar)
                raise _diverged(run_dir, step, "its weights are not finite", dist_info)
            if dist_info.is_main:
                checkpoint = save_checkpoint(run_dir, network, optimizer, scheduler, state_dict_now(),
                                             config.keep_checkpoints)
            _barrier(dist_info)
        if stop:
            stopped_early = True
            log.info("stopping after %d steps: --max-minutes %.3g reached", step, max_minutes)
            break

    _close(bar)
    return _finish(network, config, run_dir, dist_info, run_info, step=step, start_step=start_step,
                   stopped_early=stopped_early, last=last, checkpoint=checkpoint, t_start=t_start)


def _close(bar) -> None:
    if hasattr(bar, "close"):
        bar.close()


def _finite_weights(network: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(p).all()) for p in network.parameters() if p.is_floating_point())


class TrainingDiverged(InputError):
    """The loss or the weights stopped being finite (too high a learning rate, most often): the run stops, and
    what it saved before is kept."""


def _diverged(run_dir: Path, step: int, what: str, dist_info: DistInfo) -> TrainingDiverged:
    """The error for a run that diverged at ``step``; a run with no checkpoint yet has its ``run.json`` and
    ``metrics.jsonl`` removed (rank 0), so the folder takes a new run again."""
    ckpts = checkpoint_dirs(run_dir)
    if ckpts:
        kept = (f"the last good checkpoint, {ckpts[-1]}, is kept (a new run can start from its weights with `init` "
                f"{ckpts[-1] / WEIGHTS_FILE})")
    else:
        kept = "no checkpoint had been written yet"
        if dist_info.is_main:
            for name in (METRICS_FILE, RUN_FILE):
                (run_dir / name).unlink(missing_ok=True)
    return TrainingDiverged(f"training diverged at step {step}: {what}, so nothing of that step was saved; {kept}; "
                            "train again with a lower `lr` (or a smaller `clip_norm`)")


def _rotation_error_deg(out: dict, batch: dict) -> float:
    """Mean angle (degrees) between the predicted and the true ``cam_a_from_cam_b`` rotations of a pair batch."""
    with torch.no_grad():
        pair = out["pair"]
        R = pose_from_prediction(pair["translation"], pair["quaternion"])[:, :3, :3].double().cpu().numpy()
        err = rotation_error_deg(R, batch["cam_a_from_cam_b"][:, :3, :3].double().cpu().numpy())
    return float(err.mean())


def _finish(network, config, run_dir, dist_info, run_info, *, step, start_step, stopped_early, last, checkpoint,
            t_start) -> dict:
    """The end of a run: the summary (with every rank's weight hash), ``weights.safetensors`` and
    ``summary.json`` (rank 0); ``RuntimeError`` when DDP ranks ended with different weights."""
    # every rank hashes its weights: DDP must have kept them identical (recorded in summary.json)
    if step == start_step and not last:  # nothing trained in this call (a finished run resumed): keep what it logged
        last = _last_metrics(run_dir, step)
    digest = state_dict_hash(network)
    hashes = [digest]
    if dist_info.world > 1:
        import torch.distributed as dist

        hashes = [None] * dist_info.world
        dist.all_gather_object(hashes, digest)
    summary = {"step": step, "stopped_early": stopped_early, "last": last,
               "checkpoint": str(checkpoint) if checkpoint else None, "wall_s": time.perf_counter() - t_start,
               "world_size": dist_info.world, "weights_sha256": hashes, "ranks_identical": len(set(hashes)) == 1}
    if dist_info.is_main:
        from seqplanes.model import weights

        if step == start_step and checkpoint is None and checkpoint_dirs(run_dir):
            checkpoint = checkpoint_dirs(run_dir)[-1]  # nothing left to do: keep the existing final state
            summary["checkpoint"] = str(checkpoint)
        weights.save(network, run_dir / WEIGHTS_FILE, _weights_metadata(step, config.phase, run_info))
        write_json_atomic(run_dir / SUMMARY_FILE, summary)
    _barrier(dist_info)
    if not summary["ranks_identical"]:
        raise RuntimeError(f"ranks finished with different weights ({hashes}); distributed training went wrong")
    return summary


def state_dict_hash(network: torch.nn.Module) -> str:
    """A SHA-256 of a network's parameters and buffers (name order), for cross-rank equality checks."""
    import hashlib

    h = hashlib.sha256()
    for name, t in sorted(network.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------------
# runs as the CLI starts them: model preset, data source, resume from a run folder
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DataSpec:
    """Where training samples come from: on-the-fly synthetic scenes from a seed range, or sequence folders."""

    source: Source = "synth"  # "synth", "folder" or "dataset" (a public split read by seqplanes.datasets)
    synth_seed: int = 0  # first scene seed; samples use seeds synth_seed .. synth_seed + num - 1
    num: int = 100_000  # number of synthetic samples in the seed range
    size: tuple[int, int] = FALLBACK_INPUT_SIZE  # W, H of the training tensors
    mode: PairMode = "sparse"  # synthetic pair sampling mode: sparse, video or mix
    data: str | None = None  # folder of sequence folders (source "folder") or the dataset root (source "dataset")
    dataset: str | None = None  # scannetv2 | mp3d | scannetv1 (source "dataset")
    split: str = "train"  # split of the public dataset
    style: str = "procedural"  # synthetic rooms: procedural or catalogue ("auto" is resolved here, see synth.furnish)
    assets: str | None = None  # folder of the Sweet Home 3D catalogue (default: synth.assets' search)
    video_fraction: float | None = None  # mode "mix": fraction of rooms whose pairs are video pairs
    max_offset: int | None = None  # video pairs: frames 0 and d, d in 1..max_offset (default 5 in mix, else 1)
    reuse: int = 1  # synthetic pairs: > 1 renders them into shards ahead of the steps and uses each this often
    shards: str | None = None  # shard store folder (default <run>/shards when reuse > 1); set: shards at any reuse
    shard_size: int = 32  # pairs per shard (small: the first one is rendered while the run waits)
    keep_shards: bool = False  # keep used shards (a store shared by several runs); default: delete behind the run
    shutter_samples: int = 1  # synthetic frames: rays per pixel over the exposure (anti-aliasing; synth.render.Shutter)
    motion_blur_px: float = 0.0  # synthetic frames: half of them blurred by a camera turn of up to this many pixels
    near_views: float = 0.0  # synthetic paths: share that start close to a table, desk or shelf top, looking down

    def __post_init__(self):
        object.__setattr__(self, "size", tuple(int(v) for v in self.size))
        if self.source == "synth":
            from seqplanes.synth.furnish import STYLES, resolve_style

            if self.style not in STYLES:
                raise InputError(f"`style` must be one of {', '.join(STYLES)}, got {self.style!r}")
            try:  # recorded resolved in run.json, so a resumed run keeps its kind of rooms
                object.__setattr__(self, "style", resolve_style(self.style, self.assets)[0])
            except FileNotFoundError as e:
                raise InputError(f"{e}; run `make assets` or give `assets` DIR") from None
        if self.source not in SOURCES:
            raise InputError(f"data source must be 'synth', 'folder' or 'dataset', got {self.source!r}")
        if self.source == "folder" and not self.data:
            raise InputError("`data` DIR is needed for sequence-folder training")
        if self.source == "dataset" and not (self.dataset and self.data):
            raise InputError("`dataset` NAME needs `data` DIR (the dataset's folder); see docs/datasets.md")
        W, H = self.size
        if W % 32 or H % 32:
            raise InputError(f"`size` {W}x{H}: width and height must be multiples of 32 (e.g. 256x192, 128x96)")
        validate.integer(self.num, "`num`", low=1)
        validate.integer(self.synth_seed, "`synth_seed`", low=0)
        validate.image_size(W, H, "`size`")
        if self.mode not in PAIR_MODES:
            raise InputError(f"`mode` must be sparse, video or mix, got {self.mode!r}")
        if (self.mode == "mix") != (self.video_fraction is not None):
            raise InputError("`video_fraction` F is needed with `mode` mix, and only there")
        if self.video_fraction is not None and not 0.0 <= self.video_fraction <= 1.0:
            raise InputError(f"`video_fraction` must be in [0, 1], got {self.video_fraction}")
        if self.max_offset is not None and self.max_offset < 1:
            raise InputError(f"`max_offset` must be >= 1, got {self.max_offset}")
        if self.reuse < 1 or self.shard_size < 1:
            raise InputError(f"`reuse` and `shard_size` must be >= 1, got {self.reuse} and {self.shard_size}")
        if self.uses_shards and self.source != "synth":
            raise InputError("`reuse` / `shards` apply to synthetic pairs only")
        validate.integer(self.shutter_samples, "`shutter_samples`", low=1)
        if self.motion_blur_px < 0 or (self.motion_blur_px > 0 and self.shutter_samples < 2):
            raise InputError(f"`motion_blur_px` {self.motion_blur_px}: must be >= 0, and > 0 needs "
                             "`shutter_samples` >= 2 (the instants the blur is sampled at; 4 is a good choice)")
        if not 0.0 <= self.near_views <= 1.0:
            raise InputError(f"`near_views` must be a share in [0, 1], got {self.near_views}")

    @property
    def uses_shards(self) -> bool:
        return self.reuse > 1 or self.shards is not None

    @property
    def shutter(self):
        """The synthetic camera's ``synth.render.Shutter``."""
        from seqplanes.synth.render import Shutter

        return Shutter(self.shutter_samples, float(self.motion_blur_px))

    @property
    def video_max_offset(self) -> int:
        return self.max_offset if self.max_offset is not None else (5 if self.mode == "mix" else 1)


def build_dataset(spec: DataSpec, phase: str, max_planes: int = 19, run_dir: str | os.PathLike = ".",
                  rank: int = 0) -> tuple[Dataset, Callable]:
    """``(dataset, collate)`` of frames (phase ``mono``) or pairs (phase ``pair``) for ``spec``.

    ``max_planes`` (largest first) should leave one query for the non-plane instance: ``num_queries - 1``, so
    every target can be matched. Synthetic pairs with shards (``spec.uses_shards``) come from a
    ``train.data.ShardedPairs`` over ``spec.shards`` (default ``run_dir/shards``), read as consumer ``rank``.
    """
    from seqplanes import samples
    from seqplanes.synth import dataset as ds

    if spec.source == "dataset":
        from seqplanes.datasets import training_dataset

        return training_dataset(spec.dataset, spec.data, spec.split, phase, spec.size, max_planes=max_planes)
    if spec.source == "synth":
        if phase == "mono" and spec.uses_shards:
            raise InputError("`reuse` / `shards` apply to pair training (`phase` pair) only")
        if phase == "mono":
            # independent random views (several per room) for single-view training
            return (ds.SynthFrameDataset(spec.synth_seed, spec.num, spec.size, mode="random", max_planes=max_planes,
                                         style=spec.style, assets=spec.assets, shutter=spec.shutter,
                                         near_views=spec.near_views),
                    samples.collate_frames)
        pairs = ds.SynthPairDataset(spec.synth_seed, spec.num, spec.size, mode=spec.mode, max_planes=max_planes,
                                    style=spec.style, assets=spec.assets, video_fraction=spec.video_fraction,
                                    max_offset=spec.video_max_offset, shutter=spec.shutter,
                                    near_views=spec.near_views)
        if not spec.uses_shards:
            return pairs, samples.collate_pairs
        from seqplanes.synth.shards import ShardStore
        from seqplanes.train.data import ShardedPairs, run_token

        store = ShardStore.for_dataset(spec.shards or Path(run_dir) / "shards", pairs, spec.shard_size)
        return ShardedPairs(store, spec.reuse, max_planes, seed=spec.synth_seed, run=run_token(run_dir),
                            consumer=str(rank), keep=spec.keep_shards), samples.collate_pairs
    try:
        folder = ds.SequenceFolderDataset(spec.data, pairs=phase == "pair", size=spec.size, max_planes=max_planes)
    except FileNotFoundError as e:
        raise InputError(f"`data` {spec.data}: {e}; pass a sequence folder or a folder of them") from e
    return folder, samples.collate_pairs if phase == "pair" else samples.collate_frames


def read_run_info(path: Path) -> dict:
    """A run's ``run.json``: a JSON object with ``train``, ``model`` and ``data`` objects; ``InputError`` naming
    the file otherwise (empty, cut short, binary, edited into something else)."""
    try:
        info = json.loads(path.read_bytes().decode("utf-8"))
    except (ValueError, RecursionError) as e:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise InputError(f"{path} is not valid JSON ({_one_line(e, 120)}): it is damaged or not a seqplanes run.json; "
                         "restore it or start a new run") from None
    except OSError as e:
        raise InputError(f"{path} cannot be read ({e.strerror})") from None
    if not isinstance(info, dict) or not all(isinstance(info.get(k), dict) for k in ("train", "model", "data")):
        raise InputError(f"{path} is not a seqplanes run.json (it needs the objects 'train', 'model' and 'data'); "
                         "restore it or start a new run")
    return info


def _run_configs(info: dict, path: Path, changes: dict):
    """``(TrainConfig, DataSpec, ModelConfig)`` of a run's ``run.json`` (``changes`` applied to the training
    config); ``InputError`` naming the file when a value is not one these take."""
    from seqplanes.model.config import ModelConfig

    try:
        config = TrainConfig.from_dict({**info["train"], **changes})
        data = DataSpec(**info["data"])
        return config, data, ModelConfig.from_dict(info["model"])
    except InputError as e:  # a value of the file, not an option of this call: its name without backticks
        raise InputError(f"{path}: {_one_line(str(e).replace('`', ''), 300)}") from None
    except (TypeError, ValueError, KeyError, AttributeError) as e:
        raise InputError(f"{path} holds a configuration this version cannot use ({_one_line(e)}); restore it or "
                         "start a new run") from None


def build_network(preset: str | None, init: str | None = None):
    """A fresh network of ``preset`` (``tiny``, ``cpu``, ``paper``; default ``cpu``), or the weights ``init``
    (with their own config, which must then equal ``preset`` if one is given)."""
    from seqplanes.model import weights
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network

    if init:
        network = weights.load(init).train()
        if preset is not None and network.config != ModelConfig.preset(preset):
            raise InputError(f"`init` {init} holds a model that is not the {preset!r} preset; drop `preset` "
                             "(the weights bring their own config) or pass matching weights")
        return network
    return Network(ModelConfig.preset(preset or "cpu"))


def run(
    out: str | os.PathLike,
    *,
    preset: str | None = None,
    init: str | None = None,
    data: DataSpec | None = None,
    config: TrainConfig | None = None,
    resume: bool = False,
    overrides: dict | None = None,
    max_minutes: float | None = None,
    device: str = "auto",
    progress: Progress = no_progress,
) -> dict:
    """Build model and data and :func:`train` into ``out``; under ``torchrun`` every rank calls this.

    With ``resume``, model, data and training configs come from ``out/run.json``; ``overrides`` may change
    ``steps``, ``workers``, ``checkpoint_every`` and ``log_every`` there (a changed ``steps`` moves the decay steps).
    """
    from seqplanes.model.network import Network

    out = Path(out)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = validate.device(device, "`device`")
    dist_info = init_distributed(device)
    if device.startswith("cuda"):
        device = f"cuda:{dist_info.local_rank}"
        torch.cuda.set_device(dist_info.local_rank)
    if resume:
        info_path = out / RUN_FILE
        if not info_path.is_file():
            raise InputError(f"`resume` {out}: {info_path} not found; pass the `out` folder of an earlier run")
        info = read_run_info(info_path)
        allowed = {"steps", "workers", "checkpoint_every", "log_every"}
        for k in overrides or {}:
            if k not in allowed:
                raise InputError(f"`resume` cannot change {k!r}; only {sorted(allowed)}")
        changes = {k: v for k, v in (overrides or {}).items() if v is not None}
        config, data, model_config = _run_configs(info, info_path, changes)
        preset, init = info.get("preset", preset), info.get("init")
        network = Network(model_config)
    else:
        if dist_info.is_main:
            check_new_run_dir(out)  # before the model and the data are built
        config = config or TrainConfig()
        data = data or DataSpec()
        torch.manual_seed(config.seed)  # the same initial weights on every rank (DDP also broadcasts rank 0's)
        network = build_network(preset, init)
    dataset, collate = build_dataset(data, config.phase, max_planes=network.num_queries - 1, run_dir=out,
                                     rank=dist_info.rank)
    run_info = {"data": dataclasses.asdict(data), "preset": preset, "init": init, "world_size": dist_info.world}
    return train(network, dataset, config, out, collate=collate, resume=resume, max_minutes=max_minutes,
                 device=device, dist_info=dist_info, run_info=run_info,
                 progress=progress if dist_info.is_main else no_progress)
