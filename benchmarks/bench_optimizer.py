"""Seconds per AdamW step on the cpu preset's parameters: torch's per-tensor loop, foreach, and fused kernels.

    python benchmarks/bench_optimizer.py [--preset cpu] [--repeats 20] [--threads 1] [--json FILE]

The parameter groups are ``train.loop.build_optimizer``'s (backbone / rest x decayed / not decayed); every
implementation steps the same parameters with the same random gradients, interleaved (loop, foreach, fused, loop,
...) so load drift on the shared cores hits them alike. Printed: median milliseconds per step and the ratio to the
per-tensor loop; gradient-norm clipping (``clip_grad_norm_``, part of the training step's ``optim_s``) beside it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    import torch

    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network
    from seqplanes.train.loop import TrainConfig, build_optimizer

    torch.set_num_threads(args.threads)
    net = Network(getattr(ModelConfig, args.preset)())
    groups = build_optimizer(net, TrainConfig()).param_groups
    params = [q for g in groups for q in g["params"]]
    for q in params:
        q.grad = torch.randn_like(q) * 1e-3
    kinds = {"loop": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}
    optimizers = {name: torch.optim.AdamW([{k: v for k, v in g.items() if k not in ("foreach", "fused")}
                                           for g in groups], **kw) for name, kw in kinds.items()}
    seconds = {name: [] for name in (*kinds, "clip")}
    for r in range(args.repeats + 3):  # the first 3 rounds warm up (state allocation)
        for name, opt in optimizers.items():
            t = time.perf_counter()
            opt.step()
            if r >= 3:
                seconds[name].append(time.perf_counter() - t)
        t = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        if r >= 3:
            seconds["clip"].append(time.perf_counter() - t)
    ms = {name: 1000 * statistics.median(v) for name, v in seconds.items()}
    print(f"{args.preset} preset, {sum(q.numel() for q in params) / 1e6:.1f} M parameters in {len(params)} tensors, "
          f"{args.threads} thread(s), median of {args.repeats}:")
    for name, v in ms.items():
        ratio = f"  ({ms['loop'] / v:.2f}x the loop)" if name in kinds else ""
        print(f"  {name:8s} {v:7.1f} ms{ratio}")
    if args.json:
        Path(args.json).write_text(json.dumps({"preset": args.preset, "threads": args.threads,
                                               "repeats": args.repeats, "ms_median": ms}, indent=1))


if __name__ == "__main__":
    main()
