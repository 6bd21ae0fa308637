"""Every benchmark script imports: a rename in the package that a script still uses fails here, not in the next
session's measurement."""

import importlib.util
import sys
from pathlib import Path

import pytest

BENCHMARKS = sorted((Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py"))


def test_there_are_benchmarks():
    assert len(BENCHMARKS) >= 10


@pytest.mark.parametrize("path", BENCHMARKS, ids=lambda p: p.stem)
def test_benchmark_script_imports(path, monkeypatch):
    monkeypatch.setattr(sys, "argv", [str(path), "--help"])
    monkeypatch.syspath_prepend(str(path.parent))  # as when the script runs: its folder is on sys.path
    spec = importlib.util.spec_from_file_location(f"_bench_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # runs the imports; main() is behind ``if __name__ == "__main__"``
    assert callable(getattr(module, "main", None)), f"{path.name} has no main()"


def test_trajectory_bench_reads_bundle_option_changes():
    path = next(p for p in BENCHMARKS if p.stem == "bench_trajectory_colmap")
    spec = importlib.util.spec_from_file_location("_bench_trajectory", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.bundle_changes(["gauge=farthest", "function_tolerance=1e-6", "processes=false"]) == {
        "gauge": "farthest", "function_tolerance": 1e-6, "processes": False}
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        module.bundle_changes(["gauge"])


def test_trajectory_bench_takes_colmaps_median_run():
    path = next(p for p in BENCHMARKS if p.stem == "bench_trajectory_colmap")
    spec = importlib.util.spec_from_file_location("_bench_trajectory", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    runs = [{"seed": 0, "ate": 0.024}, {"seed": 1, "ate": 0.87}, {"seed": 2, "ate": 0.025}]
    assert module.median_run(runs)["seed"] == 2
    assert module.median_run(runs[:2])["seed"] == 0  # an even count: the lower middle run
    assert module.median_run([{"seed": 0, "ate": float("nan")}, {"seed": 1, "ate": 0.03},
                              {"seed": 2, "ate": 0.05}])["seed"] == 2  # a failed run (no pose) counts as the worst
