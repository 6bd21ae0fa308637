"""Which engine poses our keypoints: COLMAP's incremental mapper on our own keypoints and matches, beside
``fusion/bundle.py`` on the same predictions (issue 29, item 1: "measure them on the same tracks; keep one engine").

    python benchmarks/bench_mapper_engine.py DIR [--stride S] [--max-frames N] [--intrinsics K.txt]
        [--gt-poses-tum POSES.txt] [--json F]

One process: the frames are predicted once with the default options. Then, on those predictions:
- ``ours``: ``pipeline.fuse`` with the default options, without the frames (so without the multi-view planes,
  which come after the poses and do not change them);
- ``mapper``: a COLMAP database written from the predictions alone (``io.colmap.write_match_database``: one PINHOLE
  camera of the frames' K, each frame's keypoints those that any verified pair kept as inliers, and as each pair's
  verified two-view geometry the inlier matches of the keypoint-posed pairs, the matches ``bundle.keypoint_tracks``
  joins into tracks), then ``pycolmap.incremental_mapping`` with the intrinsics held, as
  ``io.colmap.run_sequence_sfm`` runs it;
- ``mapper+track pairs``: the same with the track pairs' inlier matches too (``SiftOptions.track_window``).
Per method: ATE after the Sim(3) alignment on the frames it posed, median rotation and translation-direction errors
of the adjacent pairs, frames posed, 3D points, seconds (ours: fuse; the mapper: the mapping call).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_trajectory_colmap import _errors  # noqa: E402

from seqplanes.colmap_runtime import import_pycolmap, set_colmap_log  # noqa: E402
from seqplanes.features.verify import KEYPOINT_ROTATION_SOURCES  # noqa: E402
from seqplanes.io.colmap import write_match_database  # noqa: E402
from seqplanes.io.frames import read_frames  # noqa: E402
from seqplanes.jobs import load_predictor  # noqa: E402
from seqplanes.pipeline import ReconstructOptions, fuse, predict  # noqa: E402
from seqplanes.types import SequencePredictions  # noqa: E402


def matched_pairs(predictions: SequencePredictions, track_pairs: bool) -> list:
    """The pairs whose inlier matches the bundle adjustment joins into tracks (and the track pairs')."""
    pairs = [p for p in predictions.pairs if p.evidence is not None and p.evidence.inliers is not None
             and p.evidence.source in KEYPOINT_ROTATION_SOURCES]
    return pairs + (list(predictions.track_pairs) if track_pairs else [])


def run_mapper(predictions: SequencePredictions, track_pairs: bool, work: Path) -> dict:
    """COLMAP's incremental mapper on the predictions' matches: ``{world_from_cam [n, 4, 4] (NaN where not
    posed), points, seconds}``."""
    pycolmap = import_pycolmap()
    database = work / "database.db"
    database.unlink(missing_ok=True)
    write_match_database(database, predictions.K, (predictions.width, predictions.height), predictions.names,
                         {(p.a, p.b): (p.evidence.inliers.xy_a, p.evidence.inliers.xy_b)
                          for p in matched_pairs(predictions, track_pairs)})
    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = options.ba_refine_principal_point = options.ba_refine_extra_params = False
    options.mapper.abs_pose_refine_focal_length = options.mapper.abs_pose_refine_extra_params = False
    options.num_threads = 1
    options.random_seed = 0
    options.min_model_size = 3
    options.extract_colors = False
    out = work / "sparse"
    out.mkdir(exist_ok=True)
    t = time.perf_counter()
    models = pycolmap.incremental_mapping(database, work, out, options=options)
    seconds = time.perf_counter() - t
    W = np.full((predictions.num_frames, 4, 4), np.nan)
    if not models:
        return {"world_from_cam": W, "points": 0, "seconds": seconds}
    best = max(models.values(), key=lambda r: r.num_reg_images())
    names = list(predictions.names)
    for image in best.images.values():
        if image.has_pose:
            W[names.index(image.name)] = np.linalg.inv(np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]]))
    return {"world_from_cam": W, "points": int(best.num_points3D()), "seconds": seconds}


def run(path: str, *, stride: int = 1, max_frames: int | None = None, intrinsics: str | None = None,
        gt_poses_tum: str | None = None) -> dict:
    frames = read_frames(path, intrinsics=intrinsics, stride=stride, max_frames=max_frames, gt_poses_tum=gt_poses_tum)
    gt = frames.gt_world_from_cam
    if gt is None:
        raise SystemExit(f"{path} has no ground-truth poses (give --gt-poses-tum for a folder of images)")
    options = ReconstructOptions()
    predictions = predict(frames, load_predictor()[0], options)
    t = time.perf_counter()
    scene = fuse(predictions, options)
    out = {"input": path, "stride": stride, "max_frames": max_frames, "frames": len(frames),
           "ours": _errors(scene.world_from_cam, gt) | {"points": (scene.report.bundle or {}).get("tracks", 0),
                                                        "seconds": time.perf_counter() - t}}
    with tempfile.TemporaryDirectory() as work:
        for name, with_tracks in (("mapper", False), ("mapper+track pairs", True)):
            result = run_mapper(predictions, with_tracks, Path(work))
            out[name] = _errors(result["world_from_cam"], gt) | {"points": result["points"],
                                                                 "seconds": result["seconds"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("input")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--max-frames", type=int)
    ap.add_argument("--intrinsics")
    ap.add_argument("--gt-poses-tum")
    ap.add_argument("--json")
    args = ap.parse_args()
    set_colmap_log("none")
    out = run(args.input, stride=args.stride, max_frames=args.max_frames, intrinsics=args.intrinsics,
              gt_poses_tum=args.gt_poses_tum)
    print(f"{out['input']} stride {out['stride']}: {out['frames']} frames")
    for name in ("ours", "mapper", "mapper+track pairs"):
        r = out[name]
        print(f"  {name:20s} ATE {r['ate']:.4f} m  rotation {r['rel_rot_deg_median']:.3f} deg  direction "
              f"{r['rel_tdir_deg_median']:.2f} deg  posed {r['frames']}/{out['frames']}  points {r['points']}  "
              f"{r['seconds']:.1f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
