"""End-to-end time of ``seqplanes reconstruct`` on a sequence with and without keypoint verification.

    python benchmarks/bench_reconstruct_speed.py [--input examples/room] [--repeats 5] [--json F]

Runs the command in fresh subprocesses, alternating ``--poses network``, the default (``auto``, with the keypoint
bundle adjustment) and ``--no-bundle``, and reports the median wall time of each and the ratio of the default to the
network's (a shared machine is noisy: compare within one run).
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


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--input", default=str(ROOT / "examples" / "room"))
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json")
    args = p.parse_args(argv)
    modes = {"network": ["--poses", "network"], "auto": [], "auto, no bundle": ["--no-bundle"]}
    times: dict[str, list[float]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for mode in times:
                out = Path(tmp) / f"{r}_{mode.replace(', ', '_').replace(' ', '_')}" / "scene.glb"
                cmd = [sys.executable, "-m", "seqplanes.cli", "reconstruct", args.input, "-o", str(out), "-q",
                       *modes[mode]]
                t = time.perf_counter()
                subprocess.run(cmd, check=True, cwd=ROOT)
                times[mode].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    report = {"input": args.input, "repeats": args.repeats, "seconds_median": med,
              "ratio_auto_over_network": med["auto"] / med["network"], "seconds": times}
    print(f"{args.input}: network {med['network']:.2f} s, auto {med['auto']:.2f} s, auto without the bundle "
          f"adjustment {med['auto, no bundle']:.2f} s (medians of {args.repeats}), "
          f"ratio auto / network {report['ratio_auto_over_network']:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
