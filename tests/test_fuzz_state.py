"""Fuzz of a training run's state files (issue 28): ``run.json``, ``metrics.jsonl`` and a checkpoint's ``state.pt``,
as ``train --resume`` reads them (``loop.read_run_info`` and the configs, ``loop.read_metrics`` and the truncation
of the log, ``loop.load_state`` and the restore into a network, optimiser and schedule). Whatever the bytes, the
reader either works or raises our ``InputError``; any other exception (exit 1 on the command line) is a bug this
test reports, and no example may take longer than ``LIMIT_S`` (a hang).

Mutations of real files (byte flips, cuts, insertions; for ``state.pt`` most of them in its pickle, where flips
change structure rather than numbers) and random JSON. ``EXAMPLES`` per property as in test_fuzz_readers.py
(``SEQPLANES_FUZZ_EXAMPLES``, default 40, half of it for ``state.pt``; ``SEQPLANES_FUZZ_RANDOM``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import zipfile
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from seqplanes.errors import InputError

EXAMPLES = int(os.environ.get("SEQPLANES_FUZZ_EXAMPLES", "40"))
DERANDOMIZE = not os.environ.get("SEQPLANES_FUZZ_RANDOM")
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=DERANDOMIZE,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
FUZZ_SLOW = settings(FUZZ, max_examples=max(1, EXAMPLES // 2))  # a restore reads the weights too (~0.3 s)
LIMIT_S = 60  # one example; a reader that loops on a damaged file fails the test instead of hanging CI


@contextmanager
def time_limit(seconds: int = LIMIT_S):
    def alarm(signum, frame):
        raise TimeoutError(f"a reader ran for more than {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A run folder as ``train`` leaves it after two steps: run.json, metrics.jsonl and checkpoints/step_00000002
    (written by the loop's own functions, without training: an optimiser step on zero gradients)."""
    from seqplanes.train import loop, run_files

    run = tmp_path_factory.mktemp("fuzz_state") / "run"
    run.mkdir()
    network, optimizer, scheduler, config = _parts()
    for p in network.parameters():
        p.grad = torch.zeros_like(p)
    optimizer.step()
    scheduler.step()
    spec = loop.DataSpec(size=(64, 64), num=8)
    run_files.write_run_info(run, config, network, {"data": dataclasses.asdict(spec), "preset": "tiny",
                                                "init": None, "world_size": 1})
    (run / loop.METRICS_FILE).write_text("".join(json.dumps({"step": s, "total": 10.0 - s, "lr": 1e-4}) + "\n"
                                                 for s in (1, 2)))
    loop.save_checkpoint(run, network, optimizer, scheduler, {"step": 2, "elapsed": 1.5, "train": config.to_dict()})
    return run


def _parts():
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network
    from seqplanes.train import loop

    torch.manual_seed(0)
    config = loop.TrainConfig(steps=2, batch=1, checkpoint_every=1, precision="fp32")
    network = Network(ModelConfig.tiny())
    optimizer = loop.build_optimizer(network, config)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: loop.lr_factor(s, config))
    return network, optimizer, scheduler, config


@st.composite
def mutated(draw, data: bytes, hot: tuple[int, int] | None = None) -> bytes:
    """``data`` with up to 4 edits: a bit flipped, a byte set, bytes inserted or removed, or the file cut (``hot``:
    the byte range most edits fall in)."""
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        if not b:
            break
        lo, hi = hot if hot and draw(st.booleans()) else (0, len(b))
        i = draw(st.integers(lo, max(lo, min(hi, len(b)) - 1)))
        kind = draw(st.sampled_from(["flip", "set", "insert", "delete", "cut"]))
        if kind == "flip":
            b[i] ^= 1 << draw(st.integers(0, 7))
        elif kind == "set":
            b[i] = draw(st.sampled_from([0, 0xFF, ord("{"), ord('"'), ord("9"), ord("\n")]))
        elif kind == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif kind == "delete":
            del b[i:i + draw(st.integers(1, 16))]
        else:
            del b[i:]
    return bytes(b)


def _works_or_input_error(read) -> None:
    with time_limit():
        try:
            read()
        except InputError as e:
            assert str(e) and "\n" not in str(e).strip(), str(e)


# ------------------------------------------------------------------------------------------------
# run.json
# ------------------------------------------------------------------------------------------------


def _read_run(run: Path) -> None:
    from seqplanes.train import loop

    path = run / loop.RUN_FILE
    loop._run_configs(loop.read_run_info(path), path, {})


@FUZZ
@given(st.data())
def test_run_json_mutations(run_dir, tmp_path_factory, data):
    original = (run_dir / "run.json").read_bytes()
    run = tmp_path_factory.mktemp("r")
    (run / "run.json").write_bytes(data.draw(mutated(original)))
    _works_or_input_error(lambda: _read_run(run))


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                       max_size=4), max_leaves=20)


@FUZZ
@given(st.sampled_from(["train", "model", "data", None]), st.text(max_size=12), json_values)
def test_run_json_values(run_dir, tmp_path_factory, section, key, value):
    info = json.loads((run_dir / "run.json").read_text())
    if section is None:
        info = value
    elif key in info[section] or not key:
        info[section][key or next(iter(info[section]))] = value
    else:
        info[section][key] = value  # an unknown key
    run = tmp_path_factory.mktemp("r")
    (run / "run.json").write_text(json.dumps(info))
    _works_or_input_error(lambda: _read_run(run))


# ------------------------------------------------------------------------------------------------
# metrics.jsonl
# ------------------------------------------------------------------------------------------------


@FUZZ
@given(st.data())
def test_metrics_mutations(run_dir, tmp_path_factory, data):
    from seqplanes.train import loop, run_files

    run = tmp_path_factory.mktemp("m")
    raw = data.draw(mutated((run_dir / "metrics.jsonl").read_bytes()) | st.binary(max_size=300))
    (run / "metrics.jsonl").write_bytes(raw)

    def read():
        loop.read_metrics(run)
        run_files.truncate_metrics(run / "metrics.jsonl", 1)

    _works_or_input_error(read)


# ------------------------------------------------------------------------------------------------
# state.pt
# ------------------------------------------------------------------------------------------------


def _pickle_span(path: Path) -> tuple[int, int]:
    """The bytes of ``state.pt``'s pickle (``data.pkl``; torch stores its members uncompressed)."""
    with zipfile.ZipFile(path) as z:
        info = next(i for i in z.infolist() if i.filename.endswith("data.pkl"))
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    return start, start + info.compress_size


@pytest.fixture(scope="module")
def parts():
    return _parts()


@FUZZ_SLOW
@given(st.data())
def test_state_mutations(run_dir, tmp_path_factory, parts, data):
    from seqplanes.train import checkpoints, loop

    ckpt_dir = loop.checkpoint_dirs(run_dir)[-1]
    original = (ckpt_dir / "state.pt").read_bytes()
    ckpt = tmp_path_factory.mktemp("s") / ckpt_dir.name
    ckpt.mkdir()
    (ckpt / "weights.safetensors").symlink_to(ckpt_dir / "weights.safetensors")
    (ckpt / "state.pt").write_bytes(data.draw(mutated(original, hot=_pickle_span(ckpt_dir / "state.pt"))))
    network, optimizer, scheduler, _ = parts
    _works_or_input_error(lambda: checkpoints.restore(ckpt, network, optimizer, scheduler))


def test_the_unmutated_state_restores(run_dir, parts):
    """The fuzzed files are sound to begin with (so the mutations are what the readers see)."""
    from seqplanes.train import checkpoints, loop

    _read_run(run_dir)
    assert [r["step"] for r in loop.read_metrics(run_dir)] == [1, 2]
    state = checkpoints.restore(loop.checkpoint_dirs(run_dir)[-1], *parts[:3])
    assert state["step"] == 2 and parts[1].state  # the optimiser holds its moments again
