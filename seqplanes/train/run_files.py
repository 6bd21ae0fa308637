"""The files of a run folder besides its checkpoints: ``run.json`` (configs), ``metrics.jsonl`` (the log, read
back and truncated on resume), ``summary.json``, and the check that a new run goes into a folder of its own."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from seqplanes.errors import InputError
from seqplanes.io.atomic import check_writable_dir, write_json_atomic
from seqplanes.train.config import TrainConfig

CHECKPOINTS = "checkpoints"
WEIGHTS_FILE = "weights.safetensors"
STATE_FILE = "state.pt"
METRICS_FILE = "metrics.jsonl"
RUN_FILE = "run.json"
SUMMARY_FILE = "summary.json"


def one_line(error, limit: int = 160) -> str:
    """An exception's text for a one-line message: line breaks escaped (a key of a damaged file may hold them)."""
    return str(error).replace("\r", "\\r").replace("\n", "\\n")[:limit]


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


def truncate_metrics(path: Path, step: int) -> None:
    """Drop log lines written after the checkpoint we resume from (they will be recomputed)."""
    if not path.exists():
        return
    kept = [line for line, row in _metrics_records(path) if row["step"] <= step]
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(b"".join(line + b"\n" for line in kept))
    os.replace(tmp, path)


def last_metrics(run_dir: Path, step: int) -> dict:
    """The last record of the run's log at or before ``step`` (empty when there is none)."""
    rows = [r for r in read_metrics(run_dir) if r["step"] <= step]
    return rows[-1] if rows else {}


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


def write_run_info(run_dir: Path, config: TrainConfig, network: torch.nn.Module, run_info: dict | None) -> None:
    """``run.json``: the training and model configs and ``run_info``."""
    check_writable_dir(run_dir / RUN_FILE, "run folder")
    info = {"train": config.to_dict(), "model": network.config.to_dict(), **(run_info or {})}
    write_json_atomic(run_dir / RUN_FILE, info)


def read_run_info(path: Path) -> dict:
    """A run's ``run.json``: a JSON object with ``train``, ``model`` and ``data`` objects; ``InputError`` naming
    the file otherwise (empty, cut short, binary, edited into something else)."""
    try:
        info = json.loads(path.read_bytes().decode("utf-8"))
    except (ValueError, RecursionError) as e:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise InputError(f"{path} is not valid JSON ({one_line(e, 120)}): it is damaged or not a seqplanes run.json; "
                         "restore it or start a new run") from None
    except OSError as e:
        raise InputError(f"{path} cannot be read ({e.strerror})") from None
    if not isinstance(info, dict) or not all(isinstance(info.get(k), dict) for k in ("train", "model", "data")):
        raise InputError(f"{path} is not a seqplanes run.json (it needs the objects 'train', 'model' and 'data'); "
                         "restore it or start a new run")
    return info


def weights_metadata(step: int, phase: str, run_info: dict | None) -> dict:
    """Metadata of a trained weights file: step, phase and the training resolution (the predictor's default)."""
    meta = {"step": str(step), "phase": phase}
    size = ((run_info or {}).get("data") or {}).get("size")
    if size:
        meta["input_size"] = f"{int(size[0])}x{int(size[1])}"
    return meta
