"""Accuracy per CPU-hour of training recipes: matched wall-clock budgets from scratch, scored on held-out pairs.

    python benchmarks/ab_recipes.py --minutes 20 --out runs/ab            # every arm, two at a time
    python benchmarks/ab_recipes.py --minutes 20 --out runs/ab --arms base no_corr
    # does the faster step buy accuracy per CPU-hour (bf16; pairs made ahead and reused 4 times)?
    python benchmarks/ab_recipes.py --minutes 60 --out runs/ab_speed --arms base bf16 bf16_reuse4 base_seed1
    # the video / sparse mixture (train --mode mix --video-fraction F), scored on held-out sparse and video pairs
    python benchmarks/ab_recipes.py --minutes 60 --out runs/mix --arms mix_f0 mix_f25 mix_f50 mix_f75 mix_f100 \
        mix_f25_seed1 --eval-modes sparse video --pairs 300 --extra "--precision bf16 --reuse 4 --workers 0"
    # model size for the budget: tiny, small and cpu presets from scratch, one at a time beside a training run
    python benchmarks/ab_recipes.py --minutes 20 --parallel 1 --out runs/size --arms size_small size_cpu size_tiny \
        --eval-modes sparse video --extra "--precision bf16 --reuse 4 --workers 0"

Each arm trains from scratch for the same wall-clock budget (``--max-minutes``; arms run ``--parallel`` at a time with
one torch thread each and share the machine, how evenly their CPU seconds say), then its final weights are evaluated
with `seqplanes evaluate` on the same held-out pairs (``--synth-seed``, never used in training; each mode of
``--eval-modes``) at the arm's own training resolution. CPU seconds of each training process (its data workers and
shard producer included) come from ``os.wait4``.
``base_seed1`` repeats ``base`` with other data and initialisation seeds: the spread between the two is the noise
floor against which the other differences should be read.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from learning_curve import heldout_row  # noqa: E402  (benchmarks/ is on sys.path when this script runs)

from seqplanes.train.loop import read_metrics  # noqa: E402

COMMON = ["--batch", "4", "--lr", "1e-4", "--warmup", "200", "--backbone-lr-mult", "1.0", "--steps", "1000000",
          "--checkpoint-every", "1000000", "--log-every", "25", "--workers", "1", "--threads", "1", "-q"]
BASE = {"preset": "cpu", "size": "128x96", "corr": "1.0", "mono": "1.0", "synth_seed": "0", "seed": "0",
        "mode": "sparse", "video_fraction": None, "style": "procedural", "train_extra": ""}

# arm -> (description, overrides of BASE, phase split: fraction of the budget spent in phase 1 or None)
ARMS = {
    "base": ("shipped recipe: cpu preset, 128x96, phase 2 from scratch, corr loss 1.0", {}, None),
    "no_corr": ("as base, correspondence loss off (the paper's pose-only supervision)", {"corr": "0"}, None),
    "res256": ("as base at 256x192", {"size": "256x192"}, None),
    "tiny": ("as base with the tiny preset", {"preset": "tiny"}, None),
    "phase_split": ("half the budget phase 1 (8 frames/step), then phase 2 from it", {}, 0.5),
    "base_seed1": ("as base, other data and init seeds (noise floor)", {"synth_seed": "7", "seed": "1"}, None),
}
# the pair mixture: a fraction F of the rooms gives video pairs (frames 0 and d, d in 1..5), the rest sparse pairs;
# the rooms are the same in every arm and a room that is video at one F is video at every larger F
for _f in (0, 25, 50, 75, 100):
    ARMS[f"mix_f{_f}"] = (f"as base, {_f}% video pairs (--mode mix --video-fraction {_f / 100:g})",
                          {"mode": "mix", "video_fraction": f"{_f / 100:g}"}, None)
ARMS["mix_f25_seed1"] = ("as mix_f25, other data and init seeds (noise floor of the mixture arms)",
                         {"mode": "mix", "video_fraction": "0.25", "synth_seed": "7", "seed": "1"}, None)
# the throughput switches of issue 12: does a faster step buy accuracy per CPU-hour?
ARMS["bf16"] = ("as base, forward under bfloat16 autocast (--precision bf16)", {"train_extra": "--precision bf16"},
                None)
ARMS["bf16_reuse4"] = ("as bf16, pairs rendered ahead into shards and each used 4 times (--reuse 4)",
                       {"train_extra": "--precision bf16 --reuse 4 --workers 0"}, None)
# realistic rooms (issue 15) against the procedural ones at the same mixture, and the mixture around it; meant to
# run from trained weights (--init) with a schedule that fits the budget (--extra "--steps N")
for _style, _short in (("catalogue", "cat"), ("procedural", "proc")):
    for _f in (20, 50, 80):
        ARMS[f"{_short}_mix{_f}"] = (f"{_style} rooms, {_f}% video pairs", {"mode": "mix", "style": _style,
                                     "video_fraction": f"{_f / 100:g}", "synth_seed": "2"}, None)
# model size for the budget (issue 12): the three small presets from scratch on the data of the long run
for _preset in ("tiny", "small", "cpu"):
    ARMS[f"size_{_preset}"] = (f"{_preset} preset from scratch, catalogue rooms, 80% video pairs",
                               {"preset": _preset, "mode": "mix", "style": "catalogue", "video_fraction": "0.8",
                                "synth_seed": "5"}, None)
DEFAULT_ARMS = ["base", "no_corr", "res256", "tiny", "phase_split", "base_seed1"]


def train_cmd(out: Path, arm: dict, phase: str, minutes: float, init: Path | None,
              extra: list[str] = ()) -> list[str]:
    """The `seqplanes train` command of one arm's stage; ``extra`` flags (every arm alike) come last and win."""
    cmd = [sys.executable, "-m", "seqplanes.cli", "train", "--out", str(out), "--phase", phase, "--size", arm["size"],
           "--synth-seed", arm["synth_seed"], "--seed", arm["seed"], "--max-minutes", f"{minutes:.3f}", *COMMON]
    if phase == "mono":
        cmd[cmd.index("--batch") + 1] = "8"  # the same images per step as 4 pairs
    else:
        cmd += ["--corr-weight", arm["corr"], "--mono-weight", arm["mono"], "--mode", arm["mode"],
                "--style", arm["style"]]
        if arm["video_fraction"] is not None:
            cmd += ["--video-fraction", arm["video_fraction"]]
    return cmd + (["--init", str(init)] if init else ["--model-size", arm["preset"]]) + arm["train_extra"].split() + \
        list(extra)


def heldout_file(out: Path, name: str, mode: str) -> Path:
    """Where an arm's held-out evaluation in ``mode`` is kept (sparse keeps the name of earlier results)."""
    return out / name / ("heldout.json" if mode == "sparse" else f"heldout_{mode}.json")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=20.0, help="training wall-clock budget per arm")
    ap.add_argument("--arms", nargs="*", default=DEFAULT_ARMS, choices=list(ARMS))
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--synth-seed", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("runs/ab"))
    ap.add_argument("--eval-modes", nargs="*", default=["sparse"], choices=["sparse", "video"],
                    help="held-out pair modes every arm is scored on (none: train only, e.g. to score the arms "
                    "with benchmarks/eval_weights.py)")
    ap.add_argument("--init", type=Path, default=None,
                    help="every arm starts from these weights (default: from scratch with the arm's preset)")
    ap.add_argument("--extra", default="", help="more `seqplanes train` flags for every arm, e.g. \"--precision bf16\"")
    args = ap.parse_args()
    extra = args.extra.split()
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    todo = [a for a in args.arms if a not in results]  # finished arms are kept: the script can be rerun after a stop

    for r in range(0, len(todo), args.parallel):
        group = todo[r: r + args.parallel]
        arms = {name: {**BASE, **ARMS[name][1]} for name in group}
        usage = {name: {"wall_s": 0.0, "cpu_s": 0.0} for name in group}
        plans, finals, chains = {}, {}, []
        for name in group:  # each arm is a chain of stages; the arms of a round run side by side
            split = ARMS[name][2]
            plans[name] = [("mono", args.minutes * split), ("pair", args.minutes * (1 - split))] if split else \
                [("pair", args.minutes)]
            cmds, init = [], args.init
            for phase, minutes in plans[name]:
                run_dir = args.out / name / phase
                cmds.append(train_cmd(run_dir, arms[name], phase, minutes, init, extra))
                init = run_dir / "weights.safetensors"
            finals[name] = init
            chains.append((name, cmds, [args.out / name / f"{p}.log" for p, _ in plans[name]]))
        _run_chains(chains, usage)

        # evaluate the round's arms side by side, one thread each
        evals = []
        for name in group:
            size = arms[name]["size"]
            cmds = [[sys.executable, "-m", "seqplanes.cli", "evaluate", "--weights", str(finals[name]),
                     "--synth-seed", str(args.synth_seed), "--pairs", str(args.pairs), "--mode", mode,
                     "--size", size, "--json", str(heldout_file(args.out, name, mode)), "--threads", "1", "-q"]
                    for mode in args.eval_modes]
            evals.append((name, cmds, [args.out / name / "evaluate.log"] * len(cmds)))
        if args.eval_modes:
            _run_chains(evals)
        for name in group:
            last = {p: read_metrics(args.out / name / p)[-1] for p, _ in plans[name]}  # each stage's last log line
            results[name] = {
                "description": ARMS[name][0], "recipe": arms[name], "extra": extra, "minutes": args.minutes,
                "steps": {p: m["step"] for p, m in last.items()},
                "train_wall_s": round(usage[name]["wall_s"], 1), "train_cpu_s": round(usage[name]["cpu_s"], 1),
                "images_per_s_last": last["pair"]["images_per_s"],
            }
            for mode in args.eval_modes:
                s = json.loads(heldout_file(args.out, name, mode).read_text())
                key = "heldout" if mode == "sparse" else f"heldout_{mode}"
                results[name][key] = {"pairs": s["pairs"], **heldout_row(s)}
            results_path.write_text(json.dumps(results, indent=1) + "\n")
            print(json.dumps({name: results[name]}), flush=True)
    print_table(results)


def _run_chains(chains: list[tuple[str, list[list[str]], list[Path]]], usage: dict | None = None) -> None:
    """Run each arm's commands back to back, the arms side by side; add wall and CPU seconds to ``usage[arm]``."""
    usage = usage if usage is not None else {name: {"wall_s": 0.0, "cpu_s": 0.0} for name, _, _ in chains}
    errors = []

    def worker(name, cmds, logs):
        try:
            for cmd, log in zip(cmds, logs):
                log.parent.mkdir(parents=True, exist_ok=True)
                t0 = time.perf_counter()
                with open(log, "ab") as fh:
                    p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
                    _, status, ru = os.wait4(p.pid, 0)
                    p.returncode = os.waitstatus_to_exitcode(status)
                usage[name]["wall_s"] += time.perf_counter() - t0
                usage[name]["cpu_s"] += ru.ru_utime + ru.ru_stime
                if p.returncode != 0:
                    raise RuntimeError(f"{' '.join(cmd)} failed with {p.returncode}; see {log}")
        except Exception as e:  # reported after the other arms finished
            errors.append(e)

    threads = [threading.Thread(target=worker, args=c) for c in chains]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise SystemExit(str(errors[0]))


def print_table(results: dict) -> None:
    head = f"{'arm':<14} {'held-out':<8} {'steps':>10} {'cpu h':>6} {'R med':>6} {'R mean':>6} {'R<=15':>6} " \
           f"{'t med':>6} {'AP1m':>5} {'corrF':>6} {'SC':>5}"
    print(head)
    for name, r in results.items():
        steps = "+".join(str(v) for v in r["steps"].values())
        for key in [k for k in r if k.startswith("heldout")]:
            h = r[key]
            mode = key.removeprefix("heldout").lstrip("_") or "sparse"
            print(f"{name:<14} {mode:<8} {steps:>10} {r['train_cpu_s'] / 3600:6.2f} {h['rot_median_deg']:6.1f} "
                  f"{h['rot_mean_deg']:6.1f} {h['rot_le_15deg']:6.2f} {h['trans_median_m']:6.2f} "
                  f"{h['ap_1m_30deg'] or 0:5.1f} {h['corr_f'] or 0:6.3f} {h['sc'] or 0:5.3f}")


if __name__ == "__main__":
    main()
