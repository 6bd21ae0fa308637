"""Learning curve of a training run: held-out pair metrics of every checkpoint plus the training loss, as a table,
JSON and PNG plots.

    python benchmarks/learning_curve.py runs/cpu_pair_128 --pairs 100 --synth-seed 1000 --out runs/cpu_pair_128/curve

Each checkpoint is evaluated on the same held-out synthetic pairs (a seed never used in training) at the run's
training resolution, with the pair inference defaults of `seqplanes evaluate`.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def heldout_row(s: dict) -> dict:
    """The headline held-out numbers of an evaluation summary (``seqplanes evaluate --json``)."""
    return {"rot_median_deg": s["pose"]["rotation"]["median_deg"], "rot_mean_deg": s["pose"]["rotation"]["mean_deg"],
            "rot_le_15deg": s["pose"]["rotation"]["le_15deg"], "trans_median_m": s["pose"]["translation"]["median_m"],
            "ap_1m_30deg": s["ap"]["1m_30deg"]["all"], "corr_f": s["correspondence"]["f_score"],
            "sc": s["segmentation"]["sc"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--synth-seed", type=int, default=1000)
    ap.add_argument("--mode", default="sparse")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--every", type=int, default=1, help="evaluate every k-th checkpoint")
    ap.add_argument("--extra", type=Path, nargs="*", default=[], help="weights files to evaluate instead of the run's "
                    "remaining checkpoints (e.g. copies of checkpoints its keep-last-2 policy has since removed)")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--continues", type=Path, help="curve.json of the run this one was started from (--init): its "
                    "rows come first and this run's steps are counted on from its last step")
    args = ap.parse_args()

    import torch

    from seqplanes.eval import benchmark, plots
    from seqplanes.model import weights
    from seqplanes.predictors.network import NetworkPredictor
    from seqplanes.train.loop import checkpoint_dirs, read_metrics

    torch.set_num_threads(args.threads)
    run = json.loads((args.run / "run.json").read_text())
    size = tuple(run["data"]["size"])
    out = args.out or args.run / "curve"
    out.mkdir(parents=True, exist_ok=True)
    synth = benchmark.SynthPairs(args.synth_seed, args.pairs, size, args.mode)
    pairs = [synth[i] for i in range(len(synth))]  # generated once, shared by every checkpoint
    # the run keeps only its last checkpoints: copies made while it trained can be passed with --extra instead
    files = list(args.extra) or [c / "weights.safetensors" for c in checkpoint_dirs(args.run)]
    files = files[:: args.every]
    rows = []
    for path in files:
        network = weights.load(path)
        step = int(weights.read_metadata(path).get("step", -1))
        acc = benchmark.evaluate_pairs(NetworkPredictor(network, input_size=size), pairs)
        row = {"step": step, "file": str(path), **heldout_row(acc.summary(per_pair=False))}
        rows.append(row)
        print(json.dumps(row), flush=True)
    rows.sort(key=lambda r: r["step"])
    metrics = read_metrics(args.run)
    if args.continues:
        prior = json.loads(args.continues.read_text())
        offset = max(r["step"] for r in prior)
        for r in rows:
            r["step"] += offset
        for m in metrics:
            m["step"] += offset
        rows = prior + rows
    (out / "curve.json").write_text(json.dumps(rows, indent=1) + "\n")

    steps = [m["step"] for m in metrics]
    plots.line_plot(out / "train_loss.png", [("total", steps, [m["total"] for m in metrics]),
                                             ("mask dice", steps, [m["mask_dice"] for m in metrics]),
                                             ("pose rot", steps, [m["pose_r"] for m in metrics])],
                    "step", "training loss (window mean)", title=f"training loss: {args.run.name}")
    if rows:
        xs = [r["step"] for r in rows]
        plots.line_plot(out / "heldout_pose.png", [("rotation median (deg)", xs, [r["rot_median_deg"] for r in rows]),
                                                   ("train rot err (deg)", steps, [m["rot_err_deg"] for m in metrics])],
                        "step", "degrees", title=f"held-out sparse pairs ({args.pairs}) vs training")
        plots.line_plot(out / "heldout_planes.png",
                        [("AP 1m/30deg (%)", xs, [r["ap_1m_30deg"] or 0.0 for r in rows]),
                         ("corr F x100", xs, [100 * (r["corr_f"] or 0.0) for r in rows]),
                         ("SC x100", xs, [100 * (r["sc"] or 0.0) for r in rows])],
                        "step", "score", title="held-out planes and correspondences")
    print(f"wrote {out}/curve.json and PNGs")


if __name__ == "__main__":
    main()
