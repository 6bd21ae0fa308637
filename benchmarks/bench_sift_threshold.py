"""SIFT's contrast threshold (``SiftOptions.peak_threshold``) end to end: trajectory and scene on real sequences.

    python benchmarks/bench_sift_threshold.py --data ../shared/data/real/hololens_office_a:1:60
        ../shared/data/real/hololens_office_a:2 examples/room [--variants default,3.33e-3,2.22e-3] [--cache DIR]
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
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_multiview import PERTURBED_SAMPLES, perturbed  # noqa: E402

from seqplanes.eval.scene_depth import scene_depth  # noqa: E402
from seqplanes.eval.sequence import read_sequence_views  # noqa: E402
from seqplanes.eval.trajectory import compare_trajectories  # noqa: E402
from seqplanes.features.sift import SiftOptions  # noqa: E402
from seqplanes.io.predictions import read_predictions, write_predictions  # noqa: E402
from seqplanes.jobs import load_predictor  # noqa: E402
from seqplanes.pipeline import ReconstructOptions, fuse, predict  # noqa: E402


def _predictions(seq, key: str, options: ReconstructOptions, cache: str | None):
    file = Path(cache) / f"{key}.npz" if cache else None
    if file is not None and file.exists():
        return read_predictions(file)
    predictions = predict(seq.used, load_predictor()[0], dataclasses.replace(options, keep_frame_planes=False))
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        write_predictions(predictions, file)
    return predictions


def run(spec: str, thresholds: list[float], cache: str | None, perturb: int = 0) -> list[dict]:
    parts = spec.split(":")
    path, stride = parts[0], int(parts[1]) if len(parts) > 1 else 1
    max_frames = int(parts[2]) if len(parts) > 2 else None
    where = Path(path).resolve()
    seq = read_sequence_views(path, stride=stride, max_frames=max_frames)
    has_depth = seq.views.gt_depth is not None
    gt = np.asarray(seq.views.gt_world_from_cam, np.float64)[list(seq.used_index)]
    rows = []
    for peak in thresholds:
        base = ReconstructOptions()
        options = dataclasses.replace(base, sift=dataclasses.replace(base.sift, peak_threshold=peak))
        key = (f"{where.parent.name}_{where.name}_s{stride}" + (f"_m{max_frames}" if max_frames else "")
               + f"_peak{peak:.3e}")
        predictions = _predictions(seq, key, options, cache)
        adjacent = [p for p in predictions.pairs if p.b - p.a == 1]
        posed = [p for p in adjacent if p.evidence is not None and p.evidence.source == "keypoints"]
        runs = []
        for samples in (None, *(PERTURBED_SAMPLES[:perturb] if has_depth else ())):
            scene = fuse(predictions, options if samples is None else perturbed(options, samples), frames=seq.used)
            traj = compare_trajectories(scene.world_from_cam, gt)
            run_ = {"ate_m": traj["ate"], "rel_rot_deg_median": traj["rel_rot_deg_median"], "tracks": len(scene.tracks)}
            if has_depth:
                depth = scene_depth(scene, seq.views, seq.used_index).as_dict(per_view=False)
                run_ |= {"used_delta1": depth["used"]["delta1"],
                         "novel_delta1": (depth.get("novel") or {}).get("delta1")}
            runs.append(run_)
        row = {"sequence": spec, "peak_threshold": peak} | runs[0] | {
            "adjacent_keypoint_posed": f"{len(posed)}/{len(adjacent)}",
            "inliers_median": float(np.median([p.evidence.inliers_keypoints for p in posed])) if posed else 0.0,
            "keypoints_s": predictions.timings.get("keypoints", 0.0),
            "verify_s": predictions.timings.get("verify", 0.0),
            "track_pairs_s": predictions.timings.get("track_pairs", 0.0),
            "bundle_points": (scene.info.get("bundle") or {}).get("tracks"),
            "bundle_multi_view_points": (scene.info.get("bundle") or {}).get("multi_view_tracks")}
        if len(runs) > 1:
            values = [r["used_delta1"] for r in runs]
            row |= {"used_delta1_runs": values, "used_delta1_mean": float(np.mean(values)),
                    "used_delta1_sd": float(np.std(values, ddof=1))}
        rows.append(row)
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()
                          if not k.endswith("_runs")}), flush=True)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="PATH[:STRIDE[:MAX_FRAMES]] sequence folders")
    ap.add_argument("--variants", default="default,3.33e-3,2.22e-3",
                    help="comma-separated peak thresholds ('default': SiftOptions' own, 0.02 / 3)")
    ap.add_argument("--cache", default=None, help="keep each sequence's predictions here")
    ap.add_argument("--perturb", type=int, default=0,
                    help=f"also K runs with slightly changed patch centres (K <= {len(PERTURBED_SAMPLES)}): mean, sd")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    thresholds = [SiftOptions().peak_threshold if v == "default" else float(v) for v in args.variants.split(",")]
    perturb = min(max(args.perturb, 0), len(PERTURBED_SAMPLES))
    rows = [row for spec in args.data for row in run(spec, thresholds, args.cache, perturb)]
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
