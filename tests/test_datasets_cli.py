"""`seqplanes evaluate --dataset ... --root DIR` on a tiny NOPE-SAC-layout split: the oracle scores perfectly
(the single-view ScanNetv1 path is tests/test_eval_single_view.py)."""

import json

import pytest
from _datasets_fixtures import write_nopesac_room

from seqplanes.cli import main


def test_evaluate_public_split_oracle_is_perfect(tmp_path, monkeypatch, capsys):
    root = tmp_path / "scannet"
    write_nopesac_room(root, monkeypatch)
    out = tmp_path / "eval.json"
    rc = main(["evaluate", "--dataset", "scannetv2", "--root", str(root), "--oracle", "--json", str(out), "-q"])
    assert rc == 0
    summary = json.loads(out.read_text())
    assert summary["pairs"] == 1
    assert summary["config"]["dataset"] == "scannetv2" and summary["config"]["theta"] == 0.17
    assert all(v == pytest.approx(100.0) for setting in summary["ap"].values() for v in setting.values())
    assert summary["pose"]["translation"]["median_m"] < 1e-6
    assert summary["per_pair"][0]["name"] == "scene0707_00-60__scene0707_00-20"


@pytest.mark.parametrize("argv, message", [
    (["--dataset", "scannetv1", "--root", "."], "scannetv1_plane_len<N>_val.json"),
    (["--dataset", "mp3d"], "needs --root"),
    (["--dataset", "scannetv2", "--root", "MISSING"], "not a folder"),
])
def test_evaluate_dataset_errors(argv, message, capsys):
    assert main(["evaluate", "--oracle", "-q", *argv]) == 2
    assert message in capsys.readouterr().err
