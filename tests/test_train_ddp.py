"""`seqplanes train` under `torchrun --nproc_per_node 2` (gloo, CPU): DistributedDataParallel keeps both ranks'
weights identical, each rank trains on its own shard, and only rank 0 writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from seqplanes.model import weights
from seqplanes.train.loop import StepSampler, checkpoint_dirs, state_dict_hash

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.parametrize("phase", ["mono", "pair"])
def test_two_cpu_ranks_end_with_identical_weights(tmp_path, phase):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "seqplanes.cli", "train", "--out", str(run), "--phase", phase, "--model-size", "tiny",
           "--size", "64x64", "--batch", "1", "--steps", "3", "--checkpoint-every", "2", "--log-every", "1",
           "--threads", "1", "--warmup", "1", "--device", "cpu", "-q"]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    res = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["step"] == 3
    h0, h1 = summary["weights_sha256"]
    assert h0 == h1 and summary["ranks_identical"]
    # rank 0's weights file holds exactly those weights
    assert state_dict_hash(weights.load(run / "weights.safetensors")) == h0
    assert json.loads((run / "run.json").read_text())["world_size"] == 2
    assert [c.name for c in checkpoint_dirs(run)] == ["step_00000002", "step_00000003"]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3], "one metrics line per step: rank 0 alone writes"
    # images/s counts both ranks' images
    assert all(r["images_per_s"] > 0 for r in rows)
    # nothing else was written beside the run folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_ranks_draw_disjoint_shards():
    # the sampler both ranks build under torchrun: same seed, rank offsets, no shared sample within an epoch
    a = [i for i, _ in StepSampler(40, 2, 10, 0, 0, 2, seed=0, block=4)]
    b = [i for i, _ in StepSampler(40, 2, 10, 0, 1, 2, seed=0, block=4)]
    assert not set(a) & set(b) and len(set(a) | set(b)) == 40
