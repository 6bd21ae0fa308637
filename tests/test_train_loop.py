"""The training loop and `seqplanes train`: sampling, schedule, optimiser groups, checkpoints (weights_only),
kill-and-resume equal to an uninterrupted run, --max-minutes, and CLI errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from seqplanes.cli import main
from seqplanes.model import weights
from seqplanes.model.config import ModelConfig
from seqplanes.model.network import Network
from seqplanes.train.loop import (
    StepSampler,
    TrainConfig,
    build_optimizer,
    checkpoint_dirs,
    load_state,
    lr_factor,
    state_dict_hash,
)

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--model-size", "tiny", "--size", "64x64", "--batch", "2", "--threads", "1", "--warmup", "2", "-q"]


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


# --------------------------------------------------------------------------------------------------
# sampling, schedule, optimiser
# --------------------------------------------------------------------------------------------------


def test_step_sampler_shards_ranks_and_resumes_exactly():
    full = [list(StepSampler(50, 4, 20, 0, rank, 2, seed=3, block=5)) for rank in (0, 1)]
    for rank in (0, 1):
        assert len(full[rank]) == 20 * 4
        resumed = list(StepSampler(50, 4, 20, 7, rank, 2, seed=3, block=5))
        assert resumed == full[rank][7 * 4:]
    # within one epoch (50 items = 6.25 steps of 2 ranks x 4) the ranks never share an item
    idx = lambda items: [i for i, _ in items]  # noqa: E731
    first_epoch = idx(full[0][:24]) + idx(full[1][:24])
    assert len(set(first_epoch)) == len(first_epoch) == 48
    # augmentation seeds are unique per global position
    seeds = [s for items in full for _, s in items]
    assert len(set(seeds)) == len(seeds)


def test_step_sampler_keeps_blocks_together_and_covers_every_index():
    items = [i for i, _ in StepSampler(23, 1, 23, block=4, seed=1)]
    assert sorted(items) == list(range(23))
    starts = [k for k in range(len(items)) if items[k] % 4 == 0]
    for k in starts:
        run = items[k:k + 4]
        assert run == list(range(items[k], min(items[k] + 4, 23)))[:len(run)]


def test_lr_schedule_warms_up_then_decays():
    c = TrainConfig(steps=100, warmup_steps=10, warmup_factor=0.01, decay_at=(0.8, 0.95), decay_gamma=0.1)
    assert lr_factor(0, c) == pytest.approx(0.01)
    assert lr_factor(5, c) == pytest.approx(0.505)
    assert lr_factor(10, c) == pytest.approx(1.0)
    assert lr_factor(79, c) == pytest.approx(1.0)
    assert lr_factor(80, c) == pytest.approx(0.1)
    assert lr_factor(95, c) == pytest.approx(0.01)


def test_optimizer_groups_backbone_lr_and_no_decay_for_norms_and_biases():
    net = Network(ModelConfig.tiny())
    opt = build_optimizer(net, TrainConfig(lr=1e-4, weight_decay=0.05, backbone_lr_mult=0.1))
    owner = {id(p): n for n, p in net.named_parameters()}
    embeddings = {f"{n}.weight" for n, m in net.named_modules() if isinstance(m, torch.nn.Embedding)}
    assert "decoder.query_feat.weight" in embeddings  # learned queries: no weight decay, as in Mask2Former
    seen = 0
    for g in opt.param_groups:
        for p in g["params"]:
            name = owner[id(p)]
            seen += 1
            assert g["lr"] == pytest.approx(1e-5 if name.startswith("backbone.") else 1e-4), name
            assert g["weight_decay"] == (0.0 if p.ndim <= 1 or name in embeddings else 0.05), name
    assert seen == sum(1 for p in net.parameters() if p.requires_grad)


# --------------------------------------------------------------------------------------------------
# runs through the CLI
# --------------------------------------------------------------------------------------------------


def test_train_writes_checkpoints_metrics_and_loadable_weights(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--out", str(run), "--steps", "4", "--checkpoint-every", "2", "--log-every", "1",
                 *TINY]) == 0
    assert "trained to step 4" in capsys.readouterr().out
    rows = _metrics(run)
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    for key in ("time", "lr", "images_per_s", "data_s", "cls", "mask_bce", "mask_dice", "param_l1", "param_cos",
                "depth_planar", "depth_plane", "total"):
        assert key in rows[-1], key
    terms = sum(v for k, v in rows[-1].items() if k in ("cls", "mask_bce", "mask_dice", "param_l1", "param_cos",
                                                       "depth_planar", "depth_plane"))
    assert terms == pytest.approx(rows[-1]["total"], rel=1e-5)
    ckpts = checkpoint_dirs(run)
    assert [c.name for c in ckpts] == ["step_00000002", "step_00000004"]
    state = torch.load(ckpts[-1] / "state.pt", weights_only=True)  # plain dicts and tensors only
    assert state["step"] == 4 and "optimizer" in state and "scheduler" in state and "rng" in state
    net = weights.load(run / "weights.safetensors")
    assert net.config == ModelConfig.tiny()
    assert state_dict_hash(net) == state_dict_hash(weights.load(ckpts[-1] / "weights.safetensors"))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["ranks_identical"] and summary["weights_sha256"] == [state_dict_hash(net)]
    info = json.loads((run / "run.json").read_text())
    assert info["data"]["size"] == [64, 64] and info["train"]["phase"] == "mono"
    assert weights.input_size(run / "weights.safetensors") == (64, 64)  # the predictor's default input size
    # a second --out into the same folder is refused rather than mixing two runs
    assert main(["train", "--out", str(run), "--steps", "4", *TINY]) == 2


@pytest.mark.parametrize("spelling", ["--model-size", "--preset"])
def test_model_size_and_its_old_spelling(spelling, tmp_path, monkeypatch, capsys, caplog):
    """``train --model-size`` names the network size (``reconstruct --preset`` names fusion options, issue 27); the
    old spelling ``train --preset`` works for one release, with a deprecation warning; both given must agree."""
    from seqplanes.train import loop

    runs = []

    def run(out, *, preset=None, **kwargs):
        runs.append(preset)
        return {"last": {}, "step": 0, "stopped_early": False, "wall_s": 0.0}

    monkeypatch.setattr(loop, "run", run)
    with caplog.at_level("WARNING", logger="seqplanes"):
        assert main(["train", "--out", str(tmp_path / "run"), spelling, "tiny", "--steps", "1", "-q"]) == 0
    assert runs == ["tiny"]
    warned = [r.getMessage() for r in caplog.records if "deprecated" in r.getMessage()]
    assert len(warned) == (spelling == "--preset") and all("--model-size" in w for w in warned), warned
    assert main(["train", "--out", str(tmp_path / "run2"), "--preset", "tiny", "--model-size", "cpu", "-q"]) == 2
    assert "disagree" in capsys.readouterr().err and runs == ["tiny"]
    assert "--model-size" in _train_help(capsys) and "--preset" not in _train_help(capsys)  # the old one unlisted


def _train_help(capsys) -> str:
    assert main(["train", "--help"]) == 0
    return capsys.readouterr().out


def test_pair_phase_from_phase_one_weights(tmp_path):
    mono = tmp_path / "mono"
    assert main(["train", "--out", str(mono), "--steps", "2", *TINY]) == 0
    pair = tmp_path / "pair"
    args = [a for a in TINY if a not in ("--model-size", "tiny", "--size", "64x64")]
    assert main(["train", "--out", str(pair), "--phase", "pair", "--init", str(mono / "weights.safetensors"),
                 "--steps", "2", "--log-every", "1", *args]) == 0
    # without --size, the pair phase trains at the resolution the --init weights record (64x64), not 256x192
    assert json.loads((pair / "run.json").read_text())["data"]["size"] == [64, 64]
    row = _metrics(pair)[-1]
    assert {"pose_t", "pose_r", "rot_err_deg"} <= set(row)
    mono_terms = ("cls", "mask_bce", "mask_dice", "param_l1", "param_cos", "depth_planar", "depth_plane")
    assert row["total"] == pytest.approx(sum(row[k] for k in (*mono_terms, "pose_t", "pose_r")), rel=1e-5)
    # --init with a contradicting --model-size is a clear error
    assert main(["train", "--out", str(tmp_path / "x"), "--phase", "pair", "--init", str(mono / "weights.safetensors"),
                 "--model-size", "cpu", "--steps", "1", "-q"]) == 2


def test_max_minutes_stops_cleanly_with_a_final_checkpoint(tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--out", str(run), "--steps", "100000", "--checkpoint-every", "100000",
                 "--max-minutes", "0.05", *TINY]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stopped_early"] and 0 < summary["step"] < 100000
    assert checkpoint_dirs(run)[-1].name == f"step_{summary['step']:08d}"
    assert load_state(checkpoint_dirs(run)[-1])["step"] == summary["step"]
    # and --resume continues from there (here: 2 more steps)
    assert main(["train", "--resume", str(run), "--steps", str(summary["step"] + 2), "-q", "--threads", "1"]) == 0
    assert json.loads((run / "summary.json").read_text())["step"] == summary["step"] + 2


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--steps", "1"], "either --out DIR"),
        (["train", "--resume", "/nonexistent/run"], "run.json not found"),
        (["train", "--out", "OUT", "--size", "100x64"], "multiples of 32"),
        (["train", "--out", "OUT", "--batch", "0"], "--batch must be >= 1"),
        (["train", "--out", "OUT", "--data", "/nonexistent/seqs"], "--data /nonexistent/seqs"),
    ],
)
def test_bad_arguments_are_input_errors(argv, message, tmp_path, capsys):
    argv = [str(tmp_path / "out") if a == "OUT" else a for a in argv]
    assert main(argv + ["-q"]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_resume_after_sigkill_matches_an_uninterrupted_run(tmp_path):
    base = [sys.executable, "-m", "seqplanes.cli", "train", "--steps", "12", "--checkpoint-every", "4",
            "--log-every", "1", *TINY]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    ref = tmp_path / "ref"
    subprocess.run(base + ["--out", str(ref)], check=True, env=env, cwd=ROOT, timeout=600)

    run = tmp_path / "killed"
    proc = subprocess.Popen(base + ["--out", str(run)], env=env, cwd=ROOT)
    try:
        deadline = time.time() + 600
        while not (run / "checkpoints" / "step_00000008").is_dir():
            assert proc.poll() is None, "the run ended before it could be killed"
            assert time.time() < deadline
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)  # no chance to clean up: mid-step, maybe mid-metrics-line
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert json.loads((run / "run.json").read_text())["train"]["steps"] == 12
    assert not (run / "summary.json").exists()
    subprocess.run([sys.executable, "-m", "seqplanes.cli", "train", "--resume", str(run), "-q", "--threads", "1"],
                   check=True, env=env, cwd=ROOT, timeout=600)

    a, b = _metrics(ref), _metrics(run)
    assert [r["step"] for r in b] == list(range(1, 13)), "each step logged exactly once after the resume"
    for ra, rb in zip(a, b):
        for key in ("total", "cls", "mask_dice", "depth_planar", "lr"):
            assert rb[key] == pytest.approx(ra[key], rel=1e-5, abs=1e-7), (ra["step"], key)
    assert state_dict_hash(weights.load(ref / "weights.safetensors")) == \
        state_dict_hash(weights.load(run / "weights.safetensors"))


def test_read_metrics_skips_a_line_cut_by_a_kill(tmp_path):
    from seqplanes.train.loop import read_metrics

    (tmp_path / "metrics.jsonl").write_text('{"step": 10, "total": 2.5}\n{"step": 20, "total": 2.0}\n{"step": 3')
    assert read_metrics(tmp_path) == [{"step": 10, "total": 2.5}, {"step": 20, "total": 2.0}]


def test_data_spec_resolves_the_room_style(tiny_catalog):
    """The kind of synthetic rooms is resolved when the run is defined (and so recorded in run.json): auto is
    procedural without a catalogue (SEQPLANES_ASSETS=none in tests), catalogue rooms reach the datasets."""
    from seqplanes.errors import InputError
    from seqplanes.train.loop import DataSpec, build_dataset

    assert DataSpec(style="auto").style == "procedural"
    spec = DataSpec(style="catalogue", assets=str(tiny_catalog), num=4, size=(64, 64))
    assert spec.style == "catalogue"
    frames, _ = build_dataset(spec, "mono")
    pairs, _ = build_dataset(spec, "pair")
    assert frames.style == pairs.style == "catalogue" and frames.assets == str(tiny_catalog)
    with pytest.raises(InputError, match="make assets"):
        DataSpec(style="catalogue")
    with pytest.raises(InputError, match="`style` must be one of"):
        DataSpec(style="cartoon")


def test_fused_optimizer_updates_as_the_per_tensor_adamw_does():
    """build_optimizer's fused AdamW: the same parameters after a few steps as torch's reference per-tensor AdamW
    with the same groups, within float32 round-off."""
    torch.manual_seed(0)
    net, ref = Network(ModelConfig.tiny()), Network(ModelConfig.tiny())
    ref.load_state_dict(net.state_dict())
    start = [p.detach().clone() for p in net.parameters()]
    opt = build_optimizer(net, TrainConfig(lr=1e-3, weight_decay=0.05, backbone_lr_mult=0.1))
    assert opt.defaults["fused"]
    twin = dict(zip((id(p) for p in net.parameters()), ref.parameters()))  # same architecture, same order
    ref_opt = torch.optim.AdamW([g | {"params": [twin[id(p)] for p in g["params"]]} for g in opt.param_groups],
                                foreach=False)
    gen = torch.Generator().manual_seed(1)
    for _ in range(3):
        for a, b in zip(net.parameters(), ref.parameters()):
            a.grad = torch.randn(a.shape, generator=gen) * 1e-2
            b.grad = a.grad.clone()
        opt.step()
        ref_opt.step()
    assert max(float((a - b).detach().abs().max()) for a, b in zip(net.parameters(), ref.parameters())) < 1e-6
    assert min(float((a.detach() - s).abs().max()) for a, s in zip(net.parameters(), start)) > 1e-4  # all moved
