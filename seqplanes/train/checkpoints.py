"""Checkpoints that resume exactly: ``checkpoints/step_XXXXXXXX/{weights.safetensors, state.pt}`` written
atomically, read back checked (never unpickling code), and restored into a network, optimiser, schedule and the
random-number generators."""

from __future__ import annotations

import os
import pickle
import random
import shutil
from pathlib import Path

import numpy as np
import torch

from seqplanes.errors import InputError
from seqplanes.train.run_files import CHECKPOINTS, STATE_FILE, WEIGHTS_FILE, one_line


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
        reason = one_line(e, 120) if str(e) else type(e).__name__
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


def restore(ckpt: Path, network: torch.nn.Module, optimizer, scheduler) -> dict:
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
        raise InputError(f"{ckpt / STATE_FILE} does not fit this run ({one_line(e)})") from None
    return state


def _check_optimizer_state(optimizer) -> None:
    """``ValueError`` when a loaded moment does not have its parameter's shape (torch checks only the groups)."""
    for group in optimizer.param_groups:
        for p in group["params"]:
            for name, t in optimizer.state.get(p, {}).items():
                if isinstance(t, torch.Tensor) and t.ndim and t.shape != p.shape:
                    raise ValueError(f"optimizer {name} of shape {tuple(t.shape)} for a {tuple(p.shape)} parameter")
