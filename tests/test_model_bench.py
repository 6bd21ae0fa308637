"""The ``seqplanes bench`` report: FLOP counting against a hand count, report layout, CLI errors."""

from __future__ import annotations

import json

import pytest
import torch

from seqplanes.cli import main
from seqplanes.eval.flops import bench, counted_gflops, format_table, median_ms


def test_counted_gflops_of_a_matmul_is_2mnk():
    a, b = torch.randn(64, 32), torch.randn(32, 16)
    assert counted_gflops(lambda: a @ b) == pytest.approx(2 * 64 * 32 * 16 / 1e9)


def test_median_ms_is_the_median_of_the_timed_runs(monkeypatch):
    """Runs of 5, 1 and 9 ms after a 100 ms warm-up (a fake clock): the median is 5 ms, the warm-up not counted."""
    from types import SimpleNamespace

    import seqplanes.eval.flops as flops

    durations = iter([0.100, 0.005, 0.001, 0.009])
    clock = [0.0]

    def run():
        clock[0] += next(durations)

    monkeypatch.setattr(flops, "time", SimpleNamespace(perf_counter=lambda: clock[0]))  # this module's clock
    assert median_ms(run, repeats=3, warmup=1) == pytest.approx(5.0)


def test_bench_report_layout_for_tiny():
    report = bench(["tiny"], [(64, 64), (128, 96)], repeats=1, peak_n=256)
    assert report["peak_gflops"] > 0
    rows = report["results"]
    assert [(r["preset"], r["size"]) for r in rows] == [("tiny", "64x64"), ("tiny", "128x96")]
    for r in rows:
        assert set(r) == {"preset", "size", "params", "gflops_encode", "gflops_pair", "ms_encode", "ms_pair"}
        assert r["params"] > 0 and r["gflops_encode"] > 0 and r["gflops_pair"] > 0 and r["ms_encode"] > 0
    # encode cost grows with the pixel count (~3x here); the pair head's does not depend on the image
    assert 2.0 < rows[1]["gflops_encode"] / rows[0]["gflops_encode"] < 3.5
    assert rows[1]["gflops_pair"] == pytest.approx(rows[0]["gflops_pair"])
    assert "tiny" in format_table(report) and "peak" in format_table(report)


def test_bench_cli_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--presets", "tiny", "--sizes", "64x64", "--repeats", "1", "-q", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["threads"] == 2 and report["results"][0]["size"] == "64x64"
    assert "GFLOPs" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--presets", "huge"], ["--sizes", "100x64"], ["--sizes", "abc"]])
def test_bench_cli_bad_arguments_exit_2(argv, capsys):
    assert main(["bench", *argv, "-q"]) == 2
    assert "error" in capsys.readouterr().err
