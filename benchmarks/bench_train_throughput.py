"""Training throughput on this machine: one process with T torch threads vs `torchrun` with K single-thread ranks.

    python benchmarks/bench_train_throughput.py --minutes 1.5 --size 128x96

Each configuration trains the `cpu` preset (phase 2, synthetic sparse pairs, batch 4 pairs per rank) from scratch
for ``--minutes`` and reports the median images/s of its metrics log after the first two log windows (warm-up).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from seqplanes.train.loop import read_metrics  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=1.5)
    ap.add_argument("--size", default="128x96")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--configs", nargs="*", default=["1x2", "2x1"],
                    help="RANKSxTHREADS: 1x2 = one process with 2 threads, 2x1 = torchrun with 2 one-thread ranks")
    args = ap.parse_args()
    rows = []
    for cfg in args.configs:
        ranks, threads = (int(v) for v in cfg.split("x"))
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "run"
            train = ["-m", "seqplanes.cli", "train", "--out", str(out), "--phase", "pair", "--preset", args.preset,
                     "--size", args.size, "--batch", "4", "--steps", "100000", "--warmup", "10",
                     "--checkpoint-every", "100000", "--log-every", "5", "--workers", "1", "--threads", str(threads),
                     "--max-minutes", str(args.minutes), "--corr-weight", "1.0", "--mono-weight", "1.0", "-q"]
            launcher = [sys.executable] if ranks == 1 else \
                [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks)]
            subprocess.run(launcher + train, check=True, stdout=subprocess.DEVNULL)
            lines = read_metrics(out)
        ips = [m["images_per_s"] for m in lines[2:]] or [m["images_per_s"] for m in lines]
        rows.append({"config": cfg, "ranks": ranks, "threads": threads, "steps": lines[-1]["step"],
                     "images_per_s_median": statistics.median(ips)})
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]["images_per_s_median"]
    for r in rows:
        print(f"{r['config']:>5}: {r['images_per_s_median']:6.2f} images/s  x{r['images_per_s_median'] / base:.2f}")


if __name__ == "__main__":
    main()
