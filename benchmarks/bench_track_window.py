"""Track pairs of the bundle adjustment: window and turn limit, on the same predictions, against the ground truth.

    python benchmarks/bench_track_window.py --data examples/room ../shared/data/real/hololens_office_a:2
        ../shared/data/real/hololens_office_a:1:60 [--variants 2/180,4/15] [--cache DIR] [--perturb K]

Each sequence (``PATH[:STRIDE[:MAX_FRAMES]]``) is predicted once with ``SiftOptions.track_window`` 5 (every track
pair up to 5 frames apart; kept in ``--cache``), then fused (multi-view planes on) per variant ``W/R``: the track
pairs at most ``W`` frames apart, with ``BundleOptions.max_track_rotation_deg`` ``R``. So the variants differ in
the track pairs alone: scene delta1 of the used (and novel) views, ATE after Sim(3) and the pairs' median rotation
error, tracks. ``--perturb K`` also fuses each variant K more times with the multi-view search's patch centres
changed slightly (as ``bench_multiview.py --perturb``) and reports the mean and standard deviation of the scene and
trajectory figures over all K + 1 runs: one run's scene figure moves by up to 0.05 (docs/architecture.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_multiview import PERTURBED_SAMPLES, perturbed, read_spec  # noqa: E402

from seqplanes.eval.scene_depth import scene_depth  # noqa: E402
from seqplanes.eval.trajectory import compare_trajectories  # noqa: E402
from seqplanes.io.predictions import read_predictions, write_predictions  # noqa: E402
from seqplanes.jobs import load_predictor  # noqa: E402
from seqplanes.pipeline import ReconstructOptions, fuse, predict  # noqa: E402

WIDEST = 5


def cached_predictions(seq, key: str, options: ReconstructOptions, cache: str | None):
    """``predict`` on the used frames with ``options``, read from / kept in ``cache/KEY.npz`` when given."""
    file = Path(cache) / f"{key}.npz" if cache else None
    if file is not None and file.exists():
        return read_predictions(file)
    predictions = predict(seq.used, load_predictor()[0], dataclasses.replace(options, keep_frame_planes=False))
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        write_predictions(predictions, file)
    return predictions


def fused_runs(predictions, options: ReconstructOptions, seq, perturb: int) -> tuple[list[dict], object]:
    """``(figures of each run, the default run's scene)``: the default fusion and ``perturb`` runs with slightly
    changed patch centres (none without ground-truth depth), each with its trajectory against the ground truth and,
    with depth, its scene delta1."""
    gt = np.asarray(seq.views.gt_world_from_cam, np.float64)[list(seq.used_index)]
    has_depth = seq.views.gt_depth is not None
    runs, first = [], None
    for samples in (None, *(PERTURBED_SAMPLES[:perturb] if has_depth else ())):
        scene = fuse(predictions, options if samples is None else perturbed(options, samples), frames=seq.used)
        if first is None:
            first = scene
        traj = compare_trajectories(scene.world_from_cam, gt)
        run_ = {"ate_m": traj["ate"], "rel_rot_deg_median": traj["rel_rot_deg_median"], "tracks": len(scene.tracks)}
        if has_depth:
            depth = scene_depth(scene, seq.views, seq.used_index).as_dict(per_view=False)
            run_ |= {"used_delta1": depth["used"]["delta1"], "novel_delta1": (depth.get("novel") or {}).get("delta1")}
        runs.append(run_)
    return runs, first


def with_spread(row: dict, runs: list[dict], names) -> dict:
    """``row`` with each figure of ``names`` over the runs, their mean and standard deviation (two runs or more)."""
    if len(runs) > 1:
        for name in names:
            values = [r[name] for r in runs]
            row |= {f"{name}_runs": values, f"{name}_mean": float(np.mean(values)),
                    f"{name}_sd": float(np.std(values, ddof=1))}
    return row


def print_row(row: dict) -> None:
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()
                      if not k.endswith("_runs")}), flush=True)


def run(spec: str, variants: list[tuple[int, float]], cache: str | None, perturb: int = 0) -> list[dict]:
    seq, key = read_spec(spec)
    base = ReconstructOptions()
    wide = dataclasses.replace(base, sift=dataclasses.replace(base.sift, track_window=WIDEST))
    predictions = cached_predictions(seq, f"{key}_w{WIDEST}", wide, cache)
    rows = []
    for window, turn in variants:
        kept = tuple(t for t in predictions.track_pairs if abs(t.b - t.a) <= window)
        options = dataclasses.replace(base, bundle=dataclasses.replace(base.bundle, max_track_rotation_deg=turn))
        runs, scene = fused_runs(dataclasses.replace(predictions, track_pairs=kept), options, seq, perturb)
        row = {"sequence": spec, "window": window, "max_turn_deg": turn} | runs[0] | {
            "track_pairs": scene.info["bundle"]["track_pairs"],
            "track_pairs_wide": scene.info["bundle"]["track_pairs_wide"]}
        rows.append(with_spread(row, runs, ("used_delta1", "ate_m", "tracks")))
        print_row(rows[-1])
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="PATH[:STRIDE[:MAX_FRAMES]] folders with depth")
    ap.add_argument("--variants", default="2/180,4/15", help="comma-separated WINDOW/MAX_TURN_DEG")
    ap.add_argument("--cache", default=None, help="keep each sequence's predictions here")
    ap.add_argument("--perturb", type=int, default=0,
                    help=f"also K runs with slightly changed patch centres (K <= {len(PERTURBED_SAMPLES)}): mean, sd")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    variants = [(int(w), float(r)) for w, r in (v.split("/") for v in args.variants.split(","))]
    if any(w < 1 or w > WIDEST for w, _ in variants):
        raise SystemExit(f"a window must be 1..{WIDEST}")
    run_all(args, variants, run)


def run_all(args, variants, run_one) -> list[dict]:
    """``run_one(spec, variants, cache, perturb)`` on every ``--data`` sequence, the rows written to ``--json``."""
    perturb = min(max(args.perturb, 0), len(PERTURBED_SAMPLES))
    rows = [row for spec in args.data for row in run_one(spec, variants, args.cache, perturb)]
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
