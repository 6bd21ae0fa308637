"""Training throughput on this machine: layouts (one process with T threads, `torchrun` with K single-thread ranks)
and recipe switches (precision, data made ahead), run in rounds (A B A B ...) so load drift hits them alike.

    python benchmarks/bench_train_throughput.py --steps 40 --rounds 2 --json throughput.json

A configuration is ``RANKSxTHREADS`` plus ``+`` options: ``bf16`` (``--precision bf16``), ``reuseK`` (pairs
rendered ahead into shards by a producer process and used K times), ``shards`` (shards made ahead, used once),
``wN`` (N DataLoader workers per rank;
default 1 without shards, 0 with them), ``old`` (the source tree of ``--baseline-src``, e.g. an exported earlier
commit, trained with the same recipe). Each run trains the `cpu` preset (phase 2, synthetic sparse pairs, 4 pairs per
rank and step) from scratch for ``--steps``; a configuration's figure is the median images/s of its metrics-log
windows after the first ``--warmup`` windows, pooled over rounds, with the per-step seconds of each component
(data wait, forward, losses, backward with the all-reduce, optimiser) as medians of the same windows.
``--json`` writes every configuration and, as ``images_per_s``, the figure of ``--recommended``; ``uptime``'s load
average before and after each run is kept beside it (the 2 cores are shared).

On a loaded machine wall-clock images/s mostly measure the load, so CPU time is reported too: each run is repeated
with ``--short-steps`` steps, and the difference of the two runs' CPU seconds (all their processes: ranks, data
workers, the shard producer; ``os.wait4``) over the difference of their images is ``cpu_ms_per_image``, start-up
excluded. ``cpu_images_per_s`` = ``--cores`` / that: what the work would give on that many otherwise idle cores
if no process ever waited (an upper bound for a layout that idles, e.g. one rank waiting for the other).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from seqplanes.train.loop import read_metrics  # noqa: E402

COMPONENTS = ("data_s", "forward_s", "loss_s", "backward_s", "optim_s")
RECOMMENDED = "2x1+bf16+reuse4"


def parse_config(text: str) -> dict:
    """``{"name", "ranks", "threads", "precision", "reuse", "workers", "old"}`` of a configuration string."""
    layout, *opts = text.split("+")
    ranks, threads = (int(v) for v in layout.split("x"))
    cfg = {"name": text, "ranks": ranks, "threads": threads, "precision": "fp32", "reuse": 1, "shards": False,
           "workers": None, "old": False}
    for o in opts:
        if o == "bf16":
            cfg["precision"] = "bf16"
        elif o == "old":
            cfg["old"] = True
        elif o.startswith("reuse"):
            cfg["reuse"] = int(o[5:])
            cfg["shards"] = True
        elif o == "shards":
            cfg["shards"] = True
        elif o.startswith("w"):
            cfg["workers"] = int(o[1:])
        else:
            raise SystemExit(f"unknown option {o!r} in configuration {text!r}")
    if cfg["workers"] is None:
        cfg["workers"] = 0 if cfg["shards"] else 1
    return cfg


def load_average() -> float:
    return round(os.getloadavg()[0], 2)


def run_once(cfg: dict, args, tmp: Path, steps: int) -> dict:
    out = tmp / "run"
    train = ["-m", "seqplanes.cli", "train", "--out", str(out), "--phase", "pair", "--model-size", args.preset,
             "--size", args.size, "--batch", str(args.batch), "--steps", str(steps), "--warmup", "10",
             "--checkpoint-every", "100000", "--log-every", str(args.log_every), "--workers", str(cfg["workers"]),
             "--threads", str(cfg["threads"]), "--corr-weight", "1.0", "--mono-weight", "1.0",
             "--backbone-lr-mult", "1.0", "-q"]
    # the baseline tree gets the same flags: one from before issue 12 (no --precision, no shards) takes the
    # configuration without them (plain "old")
    if not cfg["old"] or cfg["precision"] != "fp32":
        train += ["--precision", cfg["precision"]]
    if cfg["shards"]:
        train += ["--reuse", str(cfg["reuse"]), "--shards", str(tmp / "shards")]
    launcher = [sys.executable] if cfg["ranks"] == 1 else \
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(cfg["ranks"])]
    src = Path(args.baseline_src).resolve() if cfg["old"] else Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(src), OMP_NUM_THREADS=str(cfg["threads"]))
    load_before = load_average()
    t0 = time.perf_counter()
    proc = subprocess.Popen(launcher + train, stdout=subprocess.DEVNULL, env=env, cwd=src)
    _, status, usage = os.wait4(proc.pid, 0)  # CPU of the whole process tree the launcher waited for
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{cfg['name']}: training failed ({os.waitstatus_to_exitcode(status)})")
    lines = read_metrics(out)
    images = lines[-1]["step"] * args.batch * 2 * cfg["ranks"]
    return {"windows": lines[args.warmup:], "load_before": load_before, "load_after": load_average(),
            "wall_s": time.perf_counter() - t0, "cpu_s": usage.ru_utime + usage.ru_stime, "images": images}


def measure(cfg: dict, args) -> dict:
    """The long run (its windows) and the CPU seconds per image between the short and the long run."""
    runs = {}
    for name, steps in (("short", args.short_steps), ("long", args.steps)):
        with tempfile.TemporaryDirectory() as tmp:
            runs[name] = run_once(cfg, args, Path(tmp), steps)
    long, short = runs["long"], runs["short"]
    long["cpu_per_image"] = (long["cpu_s"] - short["cpu_s"]) / max(long["images"] - short["images"], 1)
    long["load_before"] = short["load_before"]
    return long


def summarise(cfg: dict, runs: list[dict], cores: int) -> dict:
    windows = [w for r in runs for w in r["windows"]]
    if not windows:
        raise SystemExit(f"{cfg['name']}: no metrics windows after warm-up; train longer (--steps)")
    row = {k: cfg[k] for k in ("name", "ranks", "threads", "precision", "reuse", "shards", "workers", "old")}
    row["images_per_s"] = round(statistics.median(w["images_per_s"] for w in windows), 2)
    row["images_per_s_runs"] = [round(statistics.median(w["images_per_s"] for w in r["windows"]), 2)
                                for r in runs if r["windows"]]
    row["windows"] = len(windows)
    row["step_s"] = {c: round(statistics.median(w[c] for w in windows), 4) for c in COMPONENTS if c in windows[0]}
    row["cpu_ms_per_image"] = round(1000 * statistics.median(r["cpu_per_image"] for r in runs), 1)
    row["cpu_ms_per_image_runs"] = [round(1000 * r["cpu_per_image"], 1) for r in runs]
    row["cpu_images_per_s"] = round(cores * 1000 / row["cpu_ms_per_image"], 2)
    row["load"] = [[r["load_before"], r["load_after"]] for r in runs]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40, help="training steps of a run")
    ap.add_argument("--short-steps", type=int, default=6, help="steps of the start-up run subtracted for CPU time")
    ap.add_argument("--rounds", type=int, default=1, help="runs per configuration, interleaved round by round")
    ap.add_argument("--size", default="128x96")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--batch", type=int, default=4, help="pairs per rank and step")
    ap.add_argument("--log-every", type=int, default=5, help="steps per metrics window")
    ap.add_argument("--warmup", type=int, default=2, help="metrics windows skipped at the start of each run")
    ap.add_argument("--configs", nargs="*", default=["1x2", "2x1", "2x1+bf16", RECOMMENDED],
                    help="configurations (module docstring); the first is the x1.00 reference")
    ap.add_argument("--recommended", default=RECOMMENDED, help="the configuration --json reports as images_per_s")
    ap.add_argument("--baseline-src", metavar="DIR", help="source tree that configurations with +old run")
    ap.add_argument("--cores", type=int, default=2, help="cores the CPU-time projection assumes")
    ap.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = ap.parse_args()
    cfgs = [parse_config(c) for c in args.configs]
    if any(c["old"] for c in cfgs) and not args.baseline_src:
        raise SystemExit("+old configurations need --baseline-src DIR")
    runs: dict[str, list] = {c["name"]: [] for c in cfgs}
    for r in range(args.rounds):
        for cfg in cfgs if r % 2 == 0 else cfgs[::-1]:
            runs[cfg["name"]].append(measure(cfg, args))
            print(json.dumps({"round": r, "config": cfg["name"],
                              **summarise(cfg, runs[cfg["name"]][-1:], args.cores)}), flush=True)
    rows = [summarise(c, runs[c["name"]], args.cores) for c in cfgs]
    base = rows[0]["images_per_s"]
    for row in rows:
        parts = " ".join(f"{k[:-2]} {v * 1000:.0f}" for k, v in row["step_s"].items())
        print(f"{row['name']:>18}: {row['images_per_s']:6.2f} images/s  x{row['images_per_s'] / base:.2f}  "
              f"{row['cpu_ms_per_image']:6.1f} CPU ms/image -> {row['cpu_images_per_s']:5.1f} images/s on "
              f"{args.cores} idle cores  (ms per step: {parts}; load {row['load']})")
    if args.json:
        by_name = {r["name"]: r for r in rows}
        rec = by_name.get(args.recommended)
        report = {"recommended": args.recommended, "images_per_s": rec["images_per_s"] if rec else None,
                  "size": args.size, "preset": args.preset, "batch_per_rank": args.batch, "steps": args.steps,
                  "rounds": args.rounds, "cpus": os.cpu_count(), "cores_assumed": args.cores, "configs": rows}
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
