"""Our trajectory (default, and without the bundle adjustment) beside COLMAP's incremental SfM, on the same frames
with the same K, against the ground-truth poses.

    python benchmarks/bench_trajectory_colmap.py DIR [--stride S] [--max-frames N] [--intrinsics K.txt]
        [--gt-poses-tum POSES.txt] [--no-colmap] [--colmap-seeds 0,1,2] [--bundle KEY=VALUE ...] [--json F]

One process: the frames are read once; ours is ``pipeline.predict`` then ``pipeline.fuse`` with the default options,
and ``fuse`` again on the same predictions with ``bundle.enabled = False`` (so the two differ only by the bundle
adjustment), and with ``--bundle`` once more with those ``BundleOptions`` changed (``ours_variant``, e.g. ``--bundle
gauge=farthest --bundle function_tolerance=1e-6``: docs/architecture.md "The gauge of the solves"); COLMAP is
``io.colmap.run_sequence_sfm`` (what ``reconstruct --colmap`` runs: SIFT on CPU, sequential matching, incremental
mapping, K fixed), its mapping once per ``--colmap-seeds`` seed on the same features and matches (a run's seconds:
those and its mapping): its row is the run of median ATE, every run in ``colmap_runs`` (a run now and then breaks:
docs/architecture.md, "COLMAP's mapper on our matches"), and ``colmap_shown`` the run that ``reconstruct --colmap``
reports (``eval.trajectory.best_run``: the most frames, the lowest reprojection error). Per method: ATE after the
Sim(3) alignment (metres of the ground truth), median rotation and translation-direction errors of the adjacent
pairs, frames posed, seconds. Ours' seconds are predict + fuse (no file writing); without the bundle adjustment,
predict + that fuse. Where our time goes: the stage timings of the default run. A shared machine is noisy: compare
within one run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from seqplanes.colmap_runtime import set_colmap_log  # noqa: E402
from seqplanes.eval.trajectory import best_run, compare_trajectories  # noqa: E402
from seqplanes.io.colmap import run_sequence_sfm  # noqa: E402
from seqplanes.io.frames import read_frames  # noqa: E402
from seqplanes.jobs import load_predictor  # noqa: E402
from seqplanes.pipeline import ReconstructOptions, fuse, predict  # noqa: E402

KEYS = ("ate", "rel_rot_deg_median", "rel_tdir_deg_median", "frames")


def _errors(world_from_cam, gt) -> dict:
    r = compare_trajectories(world_from_cam, gt)
    return {k: r[k] for k in KEYS} if r else {k: float("nan") for k in KEYS} | {"frames": 0}


def bundle_changes(pairs: list[str]) -> dict:
    """``{option: value}`` of ``KEY=VALUE`` strings (values as JSON where they parse, else strings)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--bundle takes KEY=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def run(path: str, *, stride: int = 1, max_frames: int | None = None, intrinsics: str | None = None,
        gt_poses_tum: str | None = None, colmap: bool = True, bundle: dict | None = None,
        colmap_seeds: tuple[int, ...] = (0,)) -> dict:
    frames = read_frames(path, intrinsics=intrinsics, stride=stride, max_frames=max_frames, gt_poses_tum=gt_poses_tum)
    gt = frames.gt_world_from_cam
    if gt is None:
        raise SystemExit(f"{path} has no ground-truth poses (give --gt-poses-tum for a folder of images)")
    predictor, _ = load_predictor()
    options = ReconstructOptions()
    t = time.perf_counter()
    predictions = predict(frames, predictor, options)
    t_predict = time.perf_counter() - t
    t = time.perf_counter()
    scene = fuse(predictions, options)
    t_fuse = time.perf_counter() - t
    no_bundle = dataclasses.replace(options, bundle=dataclasses.replace(options.bundle, enabled=False))
    t = time.perf_counter()
    plain = fuse(predictions, no_bundle)
    t_plain = time.perf_counter() - t
    out = {"input": path, "stride": stride, "max_frames": max_frames, "frames": len(frames),
           "ours": _errors(scene.world_from_cam, gt) | {"seconds": t_predict + t_fuse},
           "ours_no_bundle": _errors(plain.world_from_cam, gt) | {"seconds": t_predict + t_plain},
           "ours_stages": {k: round(v, 2) for k, v in scene.timings.items()},
           "ours_bundle": scene.info.get("bundle")}
    if bundle:
        variant = dataclasses.replace(options, bundle=dataclasses.replace(options.bundle, **bundle))
        t = time.perf_counter()
        other = fuse(predictions, variant)
        out["ours_variant"] = _errors(other.world_from_cam, gt) | {"seconds": t_predict + time.perf_counter() - t,
                                                                   "bundle": bundle,
                                                                   "bundle_s": round(other.timings["bundle"], 2)}
        out["ours"]["bundle_s"] = round(scene.timings["bundle"], 2)
    if colmap:
        set_colmap_log("none")
        with tempfile.TemporaryDirectory(prefix="bench-colmap-") as work:
            # the features and matches once, the mapping once per seed (run_sequence_sfm's more_seeds)
            first = run_sequence_sfm(frames, work, num_threads=max(1, os.cpu_count() or 1), seed=colmap_seeds[0],
                                     more_seeds=colmap_seeds[1:])
        shared = first.timings.get("colmap_features", 0.0) + first.timings.get("colmap_matching", 0.0)
        sfms = (first, *first.other_runs)
        runs = [_errors(sfm.world_from_cam, gt) | {
            "seed": sfm.seed, "seconds": shared + sfm.timings["colmap_mapping"], "registered": sfm.num_registered,
            "mean_reprojection_error_px": sfm.mean_reprojection_error_px,
            "stages": {k: round(v, 2) for k, v in sfm.timings.items()}} for sfm in sfms]
        out["colmap"] = median_run(runs)
        if len(runs) > 1:
            out["colmap_runs"] = runs
            out["colmap_shown"] = runs[best_run(sfms)]
    return out


def median_run(runs: list[dict]) -> dict:
    """The run of median ATE (the lower middle one of an even count): COLMAP's incremental mapper depends on its
    seed and, with more than one thread, on the order its threads finish; a run now and then breaks (the first 60
    HoloLens frames: 0.024 m with seed 0, 0.87 m with seed 1), so one run is not its figure."""
    ate = [r["ate"] if np.isfinite(r["ate"]) else np.inf for r in runs]
    return runs[int(np.argsort(ate, kind="stable")[(len(runs) - 1) // 2])]


def table(result: dict) -> str:
    rows = [f"{result['input']} stride {result['stride']}, {result['frames']} frames",
            f"{'method':16s} {'ATE m':>8s} {'rot deg':>8s} {'tdir deg':>9s} {'frames':>7s} {'seconds':>8s}"]
    for name in ("ours", "ours_no_bundle", "ours_variant", "colmap", "colmap_shown"):
        if name in result:
            r = result[name]
            if name == "colmap" and "colmap_runs" in result:
                name = f"colmap (median of {len(result['colmap_runs'])})"
            elif name == "colmap_shown":
                name = f"colmap (seed {r['seed']}, shown)"
            rows.append(f"{name:16s} {r['ate']:8.4f} {r['rel_rot_deg_median']:8.3f} {r['rel_tdir_deg_median']:9.2f} "
                        f"{r['frames']:7d} {r['seconds']:8.1f}")
    return "\n".join(rows)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("input")
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--max-frames", type=int)
    p.add_argument("--intrinsics")
    p.add_argument("--gt-poses-tum")
    p.add_argument("--no-colmap", action="store_true")
    p.add_argument("--bundle", action="append", default=[], metavar="KEY=VALUE",
                   help="also fuse with this BundleOptions field changed (repeatable): the ours_variant row")
    p.add_argument("--colmap-seeds", default="0", metavar="S[,S...]",
                   help="run COLMAP once per seed; its row is the run of median ATE, every run in colmap_runs")
    p.add_argument("--json")
    args = p.parse_args(argv)
    result = run(args.input, stride=args.stride, max_frames=args.max_frames, intrinsics=args.intrinsics,
                 gt_poses_tum=args.gt_poses_tum, colmap=not args.no_colmap, bundle=bundle_changes(args.bundle),
                 colmap_seeds=tuple(int(v) for v in args.colmap_seeds.split(",")))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=str))
    print(json.dumps(result, indent=1, default=str))
    print(table(result))


if __name__ == "__main__":
    main()
