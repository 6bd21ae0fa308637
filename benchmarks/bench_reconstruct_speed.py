"""End-to-end time of ``seqplanes reconstruct`` on a sequence, per option set, beside COLMAP on the same frames.

    python benchmarks/bench_reconstruct_speed.py [--input examples/room] [--max-frames N] [--repeats 5]
        [--modes network,auto,no-bundle] [--baseline DIR] [--json F]

Each mode runs in a fresh subprocess, the modes alternating within each repeat, and the median wall time of each
is reported with its ratio to the first mode. A mode is one of

* ``network`` (``--poses network``), ``auto`` (the default), ``no-bundle``, ``no-multiview``, ``no-texture``,
  ``fast`` / ``accurate`` (``--preset``): ``seqplanes reconstruct INPUT -o scene.glb -q`` with those flags, imports,
  reading, texturing and writing included (what a user waits for);
* ``colmap``: COLMAP's incremental SfM on the same frames with the same fixed K, in a subprocess of its own
  (``io.colmap.run_sequence_sfm``, what ``reconstruct --colmap`` runs: SIFT on CPU, sequential matching,
  incremental mapping, threads = CPU cores), imports and reading included.

``--baseline DIR`` also runs each of our modes on another checkout (e.g. a worktree of the commit before a change),
as ``MODE@base``, alternating with the others: a before / after ratio from one run.

Where the time of each of our modes goes: the median per-stage seconds of its scene.json (``Scene.timings``). A shared
machine is noisy: compare within one run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FLAGS = {"network": ["--poses", "network"], "auto": [], "no-bundle": ["--no-bundle"],
         "no-multiview": ["--no-multiview"], "no-texture": ["--no-texture"], "fast": ["--preset", "fast"],
         "accurate": ["--preset", "accurate"]}
COLMAP = """
import os, sys, tempfile
from seqplanes.colmap_runtime import set_colmap_log
from seqplanes.io.colmap import run_sequence_sfm
from seqplanes.io.frames import read_frames
set_colmap_log("none")
frames = read_frames(sys.argv[1], max_frames=int(sys.argv[2]) if sys.argv[2] != "None" else None)
with tempfile.TemporaryDirectory(prefix="bench-colmap-") as work:
    sfm = run_sequence_sfm(frames, work, num_threads=max(1, os.cpu_count() or 1))
print(sfm.num_registered, len(frames))
"""


def _command(mode: str, source: str, out: Path, max_frames: int | None) -> list[str]:
    mode = mode.removesuffix("@base")
    if mode == "colmap":
        return [sys.executable, "-c", COLMAP, source, str(max_frames)]
    limit = ["--max-frames", str(max_frames)] if max_frames else []
    return [sys.executable, "-m", "seqplanes.cli", "reconstruct", source, "-o", str(out), "-q", *limit, *FLAGS[mode]]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--input", default=str(ROOT / "examples" / "room"))
    p.add_argument("--max-frames", type=int)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--modes", default="network,auto,no-bundle",
                   help=f"comma-separated, the first the reference of the ratios: {', '.join([*FLAGS, 'colmap'])}")
    p.add_argument("--baseline", help="a checkout to run our modes on as well, as MODE@base")
    p.add_argument("--json")
    args = p.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = [m for m in modes if m not in FLAGS and m != "colmap"]
    if unknown:
        raise SystemExit(f"unknown modes {unknown}: choose from {', '.join([*FLAGS, 'colmap'])}")
    if args.baseline:
        modes += [f"{m}@base" for m in modes if m != "colmap"]
    source = str(Path(args.input).resolve())
    times: dict[str, list[float]] = {m: [] for m in modes}
    stages: dict[str, list[dict]] = {m: [] for m in modes if m != "colmap"}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for mode in modes:
                out = Path(tmp) / f"{r}_{mode}" / "scene.glb"
                t = time.perf_counter()
                # ``python -m`` imports seqplanes from its working directory: the baseline's checkout or ours
                subprocess.run(_command(mode, source, out, args.max_frames), check=True,
                               cwd=args.baseline if mode.endswith("@base") else ROOT, stdout=subprocess.DEVNULL)
                times[mode].append(time.perf_counter() - t)
                if mode in stages:
                    info = json.loads(out.with_suffix(".json").read_text())
                    stages[mode].append(info.get("timings") or info.get("info", {}).get("timings", {}))
    med = {k: statistics.median(v) for k, v in times.items()}
    where = {m: {k: round(statistics.median([s.get(k, 0.0) for s in runs]), 2) for k in runs[0]}
             for m, runs in stages.items() if runs}
    report = {"input": args.input, "max_frames": args.max_frames, "repeats": args.repeats, "seconds_median": med,
              "ratio_to_first": {k: v / med[modes[0]] for k, v in med.items()}, "stages_median": where,
              "seconds": times}
    print(f"{args.input}" + (f", first {args.max_frames} frames" if args.max_frames else "")
          + f" (medians of {args.repeats}):")
    for m in modes:
        print(f"  {m:14s} {med[m]:7.2f} s  {med[m] / med[modes[0]]:5.2f}x {modes[0]}")
    for m, s in where.items():
        print(f"  {m} stages: " + ", ".join(f"{k} {v}" for k, v in s.items()))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
