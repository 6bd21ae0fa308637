"""The training loop: phase 1 (monocular) or phase 2 (pairs), AdamW with warm-up and step decay, checkpoints that
resume exactly, a JSON-lines metrics log, and DistributedDataParallel under ``torchrun``.

Every random draw (data order, augmentation, loss point sampling) is a function of (seed, step, rank), so a run
killed and resumed from its last checkpoint repeats exactly what an uninterrupted run would have done.

This module holds :func:`train` (the step loop), :func:`run` (model and data built as the CLI asks, resume from a
run folder) and :func:`build_network`; their parts live beside it, one concern each: ``config`` (``TrainConfig``),
``dataspec`` (``DataSpec``, ``build_dataset``), ``sampler`` (``StepSampler``, ``AugmentedDataset``), ``optim``
(optimiser and schedule), ``precision`` (autocast), ``distributed`` (DDP helpers), ``checkpoints`` and
``run_files`` (``run.json``, ``metrics.jsonl``, ``summary.json``). Their public names are importable from here too.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.geometry import rotation_error_deg
from seqplanes.io.atomic import write_json_atomic
from seqplanes.model.precision import resolve_precision
from seqplanes.progress import Progress, no_progress
from seqplanes.train.augment import GeometricAugment, PhotometricAugment
from seqplanes.train.checkpoints import checkpoint_dirs, load_state, restore, save_checkpoint
from seqplanes.train.config import (
    PAIR_MODES,
    PHASES,
    PRECISIONS,
    SOURCES,
    PairMode,
    Phase,
    Precision,
    Source,
    TrainConfig,
)
from seqplanes.train.dataspec import DataSpec, build_dataset
from seqplanes.train.distributed import DistInfo, any_each, barrier, init_distributed, state_dict_hash
from seqplanes.train.losses import Criterion, pose_from_prediction
from seqplanes.train.optim import build_optimizer, lr_factor
from seqplanes.train.precision import as_float32, precision_autocast, to_device
from seqplanes.train.run_files import (
    CHECKPOINTS,
    METRICS_FILE,
    RUN_FILE,
    STATE_FILE,
    SUMMARY_FILE,
    WEIGHTS_FILE,
    check_new_run_dir,
    last_metrics,
    one_line,
    read_metrics,
    read_run_info,
    truncate_metrics,
    weights_metadata,
    write_run_info,
)
from seqplanes.train.sampler import AugmentedDataset, StepSampler

# the training API as it was when all of it lived here (its parts now live in the modules above)
__all__ = [
    "CHECKPOINTS", "METRICS_FILE", "PAIR_MODES", "PHASES", "PRECISIONS", "RUN_FILE", "SOURCES", "STATE_FILE",
    "SUMMARY_FILE", "WEIGHTS_FILE", "AugmentedDataset", "DataSpec", "DistInfo", "PairMode", "Phase", "Precision",
    "Source", "StepSampler", "TrainConfig", "TrainingDiverged", "as_float32", "build_dataset", "build_network",
    "build_optimizer", "check_new_run_dir", "checkpoint_dirs", "init_distributed", "load_state", "lr_factor",
    "precision_autocast", "read_metrics", "read_run_info", "run", "save_checkpoint", "state_dict_hash", "train",
]

log = logging.getLogger("seqplanes.train")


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
        write_run_info(run_dir, config, network, run_info)
    barrier(dist_info)

    model = _parallel_model(network, config, device, dist_info)
    model.train()
    criterion = Criterion(config.loss)
    loader = _data_loader(dataset, config, collate=collate, start_step=start_step, dist_info=dist_info)
    images_per_step = config.batch * (2 if config.phase == "pair" else 1) * dist_info.world
    producer = _shard_producer(dataset, config, start_step, dist_info)
    barrier(dist_info)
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
            state = restore(ckpt, network, optimizer, scheduler)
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
        truncate_metrics(run_dir / METRICS_FILE, start_step)
    log.info("resumed %s at step %d", ckpt, start_step)
    return start_step, elapsed_before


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


class _Window:
    """The loss terms and per-step timings summed since the last logged step, and the record they log."""

    def __init__(self):
        self.sums: dict[str, float] = {}
        self.n = 0
        self.t0, self.cpu0 = time.perf_counter(), time.process_time()

    def add(self, name: str, value: float) -> None:
        self.sums[name] = self.sums.get(name, 0.0) + value

    def clock(self, name: str, since: float) -> float:
        """Add the seconds since ``since`` to ``name``; now."""
        now = time.perf_counter()
        self.sums[name] = self.sums.get(name, 0.0) + now - since
        return now

    def record(self, step: int, elapsed: float, lr: float, images_per_step: int) -> dict:
        """The metrics record of the window ending at ``step``: per-step means."""
        dt = max(time.perf_counter() - self.t0, 1e-9)
        return {"step": step, "time": round(elapsed, 3), "lr": lr,
                "images_per_s": round(images_per_step * self.n / dt, 3),
                "cpu_s": (time.process_time() - self.cpu0) / self.n,
                **{k: v / self.n for k, v in self.sums.items()}}


def _step(model, network, batch, *, config, criterion, optimizer, scheduler, device, gen, window: _Window,
          since: float):
    """One optimiser step on ``batch`` (already on the device), each part timed into ``window`` (the forward from
    ``since``); ``(outputs, loss terms)``."""
    t = since
    with precision_autocast(device, config.precision):
        if config.phase == "mono":
            out = model(batch["image"], batch["K"])
        else:
            a, b = batch["a"], batch["b"]
            out = model(a["image"], a["K"], b["image"], b["K"])
    out = as_float32(out)
    t = window.clock("forward_s", t)
    terms = criterion.frames(out, batch, gen) if config.phase == "mono" else criterion.pairs(out, batch, gen)
    t = window.clock("loss_s", t)
    optimizer.zero_grad(set_to_none=True)
    terms["total"].backward()
    t = window.clock("backward_s", t)
    if config.clip_norm > 0:
        torch.nn.utils.clip_grad_norm_(network.parameters(), config.clip_norm)
    optimizer.step()
    scheduler.step()
    window.clock("optim_s", t)
    return out, terms


def _loop(*, network, model, config, run_dir, loader, optimizer, scheduler, criterion, device, dist_info,
          run_info, progress, max_minutes, start_step, elapsed_before, t_start, images_per_step) -> dict:
    """The step loop of :func:`train` (its state set up there)."""
    window = _Window()
    last: dict = {}
    step = start_step
    stopped_early = False
    checkpoint = None
    bar = progress(range(start_step, config.steps), desc=f"train ({config.phase})",
                   total=config.steps - start_step)
    batches = iter(loader)

    def state_dict_now() -> dict:
        return {"step": step, "elapsed": elapsed_before + time.perf_counter() - t_start, "train": config.to_dict()}

    for _ in bar:
        t = time.perf_counter()
        batch = to_device(next(batches), device)
        t = window.clock("data_s", t)
        gen = torch.Generator().manual_seed((config.seed * 1_000_003 + step) * 64 + dist_info.rank)
        out, terms = _step(model, network, batch, config=config, criterion=criterion, optimizer=optimizer,
                           scheduler=scheduler, device=device, gen=gen, window=window, since=t)
        step += 1

        for k, v in terms.items():
            window.add(k, float(v.detach()))
        if config.phase == "pair":
            window.add("rot_err_deg", _rotation_error_deg(out, batch))
        window.n += 1

        over_time = max_minutes is not None and (time.perf_counter() - t_start) > 60.0 * max_minutes
        loss = float(terms["total"].detach())
        over_time, diverged = any_each((over_time, not bool(np.isfinite(loss))), dist_info)
        if diverged:  # before anything of this step is logged or saved
            _close(bar)
            raise _diverged(run_dir, step, f"the loss is {loss}", dist_info)
        stop = over_time and step < config.steps
        do_ckpt = step % config.checkpoint_every == 0 or step == config.steps or stop
        if step % config.log_every == 0 or do_ckpt:
            last = window.record(step, elapsed_before + time.perf_counter() - t_start,
                                 max(g["lr"] for g in optimizer.param_groups), images_per_step)
            if dist_info.is_main:
                with open(run_dir / METRICS_FILE, "a") as fh:
                    fh.write(json.dumps(last) + "\n")
            if hasattr(bar, "set_postfix"):
                bar.set_postfix({k: f"{v:.3g}" for k, v in last.items()
                                 if k in ("total", "pose_r", "mask_dice", "images_per_s", "rot_err_deg")})
            window = _Window()
        if do_ckpt:
            if not _finite_weights(network):  # every rank holds the same weights: all stop here together
                _close(bar)
                raise _diverged(run_dir, step, "its weights are not finite", dist_info)
            if dist_info.is_main:
                checkpoint = save_checkpoint(run_dir, network, optimizer, scheduler, state_dict_now(),
                                             config.keep_checkpoints)
            barrier(dist_info)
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
        last = last_metrics(run_dir, step)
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
        weights.save(network, run_dir / WEIGHTS_FILE, weights_metadata(step, config.phase, run_info))
        write_json_atomic(run_dir / SUMMARY_FILE, summary)
    barrier(dist_info)
    if not summary["ranks_identical"]:
        raise RuntimeError(f"ranks finished with different weights ({hashes}); distributed training went wrong")
    return summary


def _run_configs(info: dict, path: Path, changes: dict):
    """``(TrainConfig, DataSpec, ModelConfig)`` of a run's ``run.json`` (``changes`` applied to the training
    config); ``InputError`` naming the file when a value is not one these take."""
    from seqplanes.model.config import ModelConfig

    try:
        config = TrainConfig.from_dict({**info["train"], **changes})
        data = DataSpec(**info["data"])
        return config, data, ModelConfig.from_dict(info["model"])
    except InputError as e:  # a value of the file, not an option of this call: its name without backticks
        raise InputError(f"{path}: {one_line(str(e).replace('`', ''), 300)}") from None
    except (TypeError, ValueError, KeyError, AttributeError) as e:
        raise InputError(f"{path} holds a configuration this version cannot use ({one_line(e)}); restore it or "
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
