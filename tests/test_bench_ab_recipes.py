"""benchmarks/ab_recipes.py runs the video / sparse mixture arms end to end (tiny budget, tiny network): each arm
trains with its --mode mix --video-fraction and is scored on held-out sparse and video pairs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_mix_ratio_arms_train_and_score_both_pair_modes(tmp_path):
    out = tmp_path / "mix"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "ab_recipes.py"), "--minutes", "0.05", "--out", str(out),
           "--arms", "mix_f0", "mix_f75", "--eval-modes", "sparse", "video", "--pairs", "2",
           "--extra", "--model-size tiny --size 64x64 --reuse 2 --shard-size 4 --workers 0"]
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    res = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    assert set(results) == {"mix_f0", "mix_f75"}
    for name, fraction in (("mix_f0", 0.0), ("mix_f75", 0.75)):
        r = results[name]
        assert r["heldout"]["pairs"] == 2 and r["heldout_video"]["pairs"] == 2
        data = json.loads((out / name / "pair" / "run.json").read_text())["data"]
        assert data["mode"] == "mix" and data["video_fraction"] == fraction and data["reuse"] == 2
        assert data["size"] == [64, 64]  # the extra flags win over the arm's
    assert "video" in res.stdout and "sparse" in res.stdout  # the table has a row per held-out mode
