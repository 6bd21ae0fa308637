"""float32 against bfloat16 autocast for the training step: speed (interleaved A B A B in one process) and the losses
on a fixed batch through the same weights (each term, bf16 relative to fp32).

    python benchmarks/bench_precision.py --weights seqplanes-cpu --pairs 8 --reps 8 --json precision.json

The batch is ``--pairs`` synthetic sparse pairs (seed ``--synth-seed``) at the weights' size; timings are the
median forward, loss and backward milliseconds per image over ``--reps`` steps per arm on ``--threads`` threads
(no optimiser step, so the weights stay fixed and every step sees the same network).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from seqplanes.model import weights  # noqa: E402
from seqplanes.samples import collate_pairs  # noqa: E402
from seqplanes.synth.dataset import SynthPairDataset  # noqa: E402
from seqplanes.train.loop import as_float32, precision_autocast  # noqa: E402
from seqplanes.train.losses import Criterion, LossConfig  # noqa: E402


def step(net, batch, criterion, precision: str, seed: int) -> tuple[dict, list[float]]:
    a, b = batch["a"], batch["b"]
    t0 = time.perf_counter()
    with precision_autocast("cpu", precision):
        out = net(a["image"], a["K"], b["image"], b["K"])
    out = as_float32(out)
    t1 = time.perf_counter()
    terms = criterion.pairs(out, batch, torch.Generator().manual_seed(seed))
    t2 = time.perf_counter()
    net.zero_grad(set_to_none=True)
    terms["total"].backward()
    t3 = time.perf_counter()
    return {k: float(v.detach()) for k, v in terms.items()}, [t1 - t0, t2 - t1, t3 - t2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default="seqplanes-cpu", help="weights to run (a trained network: realistic losses)")
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--synth-seed", type=int, default=50)
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    net = weights.load(args.weights).float().train()
    size = weights.input_size(args.weights) or (128, 96)
    ds = SynthPairDataset(args.synth_seed, args.pairs, size, max_planes=net.num_queries - 1)
    batch = collate_pairs([ds[i] for i in range(args.pairs)])
    criterion = Criterion(LossConfig(w_corr=1.0, mono_weight_in_pairs=1.0))
    arms = ("fp32", "bf16")
    losses = {p: step(net, batch, criterion, p, 0)[0] for p in arms}  # also the warm-up
    times: dict[str, list] = {p: [] for p in arms}
    for r in range(args.reps):
        for p in arms if r % 2 == 0 else arms[::-1]:
            times[p].append(step(net, batch, criterion, p, r)[1])
    images = 2 * args.pairs
    report = {"weights": args.weights, "size": list(size), "pairs": args.pairs, "threads": args.threads,
              "load": round(os.getloadavg()[0], 2), "arms": {}}
    for p in arms:
        ms = [statistics.median(t[i] for t in times[p]) * 1000 / images for i in range(3)]
        report["arms"][p] = {"forward_ms_per_image": round(ms[0], 2), "loss_ms_per_image": round(ms[1], 2),
                             "backward_ms_per_image": round(ms[2], 2), "losses": losses[p]}
    f32, b16 = report["arms"]["fp32"], report["arms"]["bf16"]
    fb = lambda arm: arm["forward_ms_per_image"] + arm["backward_ms_per_image"]  # noqa: E731
    report["speedup_forward_backward"] = round(fb(f32) / fb(b16), 3)
    report["relative_loss_difference"] = {k: round((losses["bf16"][k] - losses["fp32"][k]) / abs(losses["fp32"][k]), 5)
                                          for k in losses["fp32"] if losses["fp32"][k]}
    for p in arms:
        a = report["arms"][p]
        print(f"{p}: forward {a['forward_ms_per_image']:.1f}, loss {a['loss_ms_per_image']:.1f}, backward "
              f"{a['backward_ms_per_image']:.1f} ms/image; total loss {a['losses']['total']:.4f}")
    print(f"bf16 forward+backward x{report['speedup_forward_backward']:.2f}; relative loss differences "
          f"{report['relative_loss_difference']} (load {report['load']})")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
