"""The public-dataset readers feed the real training loop: a few steps of the tiny preset on a NOPE-SAC-layout
pair (phase pair) and on its single views (phase mono) run and write weights."""

import json

import pytest
import torch
from _datasets_fixtures import write_nopesac_room

from seqplanes.datasets import training_dataset
from seqplanes.errors import InputError
from seqplanes.model.config import ModelConfig
from seqplanes.model.network import Network
from seqplanes.train.loop import TrainConfig, train


@pytest.mark.parametrize("phase", ["pair", "mono"])
def test_loop_trains_on_a_public_split(tmp_path, monkeypatch, one_thread, phase):
    root = tmp_path / "scannet"
    write_nopesac_room(root, monkeypatch, split="train")
    dataset, collate = training_dataset("scannetv2", root, "train", phase, (64, 64))
    assert len(dataset) == (1 if phase == "pair" else 2)
    torch.manual_seed(0)
    config = TrainConfig.for_phase(phase, steps=2, batch=1, warmup_steps=1, log_every=1, checkpoint_every=2)
    summary = train(Network(ModelConfig.tiny()), dataset, config, tmp_path / "run", collate=collate)
    assert summary["step"] == 2 and (tmp_path / "run" / "weights.safetensors").is_file()
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert all(torch.isfinite(torch.tensor(json.loads(line)["total"])) for line in lines)


def test_training_dataset_errors(tmp_path):
    with pytest.raises(InputError, match="single-view"):
        training_dataset("scannetv1", tmp_path, "train", "pair", (64, 64))
    with pytest.raises(InputError, match="phase"):
        training_dataset("scannetv2", tmp_path, "train", "both", (64, 64))


def test_train_cli_reads_a_public_split(tmp_path, monkeypatch):
    from seqplanes.cli import main

    root = tmp_path / "scannet"
    write_nopesac_room(root, monkeypatch, split="train")
    rc = main(["train", "--out", str(tmp_path / "run"), "--phase", "pair", "--model-size", "tiny", "--dataset",
               "scannetv2", "--root", str(root), "--size", "64x64", "--steps", "2", "--batch", "1", "--warmup", "1",
               "--threads", "1", "-q"])
    assert rc == 0
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["data"]["source"] == "dataset" and run["data"]["dataset"] == "scannetv2"
    assert (tmp_path / "run" / "weights.safetensors").is_file()
    # a missing --root is a clear error, not a crash
    assert main(["train", "--out", str(tmp_path / "run2"), "--dataset", "scannetv2", "--steps", "1", "-q"]) == 2
    assert not (tmp_path / "run2").exists()
