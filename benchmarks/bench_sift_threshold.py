"""SIFT's contrast threshold (``SiftOptions.peak_threshold``) end to end: trajectory and scene on real sequences.

    python benchmarks/bench_sift_threshold.py --data ../shared/data/real/hololens_office_a:1:60
        ../shared/data/real/hololens_office_a:2 examples/room [--variants 6.67e-3,3.33e-3,default] [--cache DIR]
        [--perturb K] [--json F]

Each sequence (``PATH[:STRIDE[:MAX_FRAMES]]``, a sequence folder with ground-truth poses; depth for the scene
figures) is predicted once per threshold (kept in ``--cache``) and fused with the defaults (multi-view planes on):
ATE after Sim(3) and the pairs' median rotation error, the adjacent pairs posed by keypoints and their median inlier
count, scene delta1 of the used and novel views (where the folder has depth), tracks, and the seconds of the
keypoint stages. ``--perturb K`` adds K fusions with slightly changed multi-view patch centres (as
``bench_multiview.py --perturb``): the scene's mean and standard deviation over the K + 1 runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_multiview import PERTURBED_SAMPLES, read_spec  # noqa: E402
from bench_track_window import cached_predictions, fused_runs, print_row, run_all, with_spread  # noqa: E402

from seqplanes.features.sift import SiftOptions  # noqa: E402
from seqplanes.pipeline import ReconstructOptions  # noqa: E402


def run(spec: str, thresholds: list[float], cache: str | None, perturb: int = 0) -> list[dict]:
    seq, key = read_spec(spec)
    rows = []
    for peak in thresholds:
        base = ReconstructOptions()
        options = dataclasses.replace(base, sift=dataclasses.replace(base.sift, peak_threshold=peak))
        predictions = cached_predictions(seq, f"{key}_peak{peak:.3e}", options, cache)
        adjacent = [p for p in predictions.pairs if p.b - p.a == 1]
        posed = [p for p in adjacent if p.evidence is not None and p.evidence.source == "keypoints"]
        runs, scene = fused_runs(predictions, options, seq, perturb)
        bundle = scene.info.get("bundle") or {}
        row = {"sequence": spec, "peak_threshold": peak} | runs[0] | {
            "adjacent_keypoint_posed": f"{len(posed)}/{len(adjacent)}",
            "inliers_median": float(np.median([p.evidence.inliers_keypoints for p in posed])) if posed else 0.0,
            "keypoints_s": predictions.timings.get("keypoints", 0.0),
            "verify_s": predictions.timings.get("verify", 0.0),
            "track_pairs_s": predictions.timings.get("track_pairs", 0.0),
            "bundle_points": bundle.get("tracks"), "bundle_multi_view_points": bundle.get("multi_view_tracks")}
        rows.append(with_spread(row, runs, ("used_delta1",)))
        print_row(rows[-1])
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="PATH[:STRIDE[:MAX_FRAMES]] sequence folders")
    ap.add_argument("--variants", default="6.67e-3,3.33e-3,default",
                    help="comma-separated peak thresholds ('default': SiftOptions' own, 2.22e-3 since session 25; "
                         "COLMAP's is 0.02 / 3)")
    ap.add_argument("--cache", default=None, help="keep each sequence's predictions here")
    ap.add_argument("--perturb", type=int, default=0,
                    help=f"also K runs with slightly changed patch centres (K <= {len(PERTURBED_SAMPLES)}): mean, sd")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    thresholds = [SiftOptions().peak_threshold if v == "default" else float(v) for v in args.variants.split(",")]
    run_all(args, thresholds, run)


if __name__ == "__main__":
    main()
