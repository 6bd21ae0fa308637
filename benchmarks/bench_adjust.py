"""Global adjustment on top of the Ceres bundle adjustment: ATE, scene delta1 and fusion time, matched.

The network and keypoint stage runs once per sequence with the ``accurate`` prediction options (pairs (i, i+2),
SIFT from octave -1), or the ``fast`` ones (the network's poses, no keypoints) for the ``fast*`` variants
(``pipeline.predict``, cached with ``--cache``); each variant is one ``pipeline.fuse`` of the
same predictions with the frames, then the scene-depth protocol of ``evaluate --scene`` (``eval.scene_depth``) and
the pose errors against the ground truth (``eval.sequence.pose_errors``). Only the variant's option differs.

    python benchmarks/bench_adjust.py --data examples/room ../shared/data/real/tum_fr3_office_17 \
        ../shared/data/real/hololens_office_a:2 --cache /tmp/adjust_cache --json docs/eval/adjust.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from seqplanes import jobs
from seqplanes.eval.scene_depth import scene_depth
from seqplanes.eval.sequence import pose_errors, read_sequence_views
from seqplanes.fusion.adjust import AdjustOptions
from seqplanes.io.frames import read_frames
from seqplanes.io.predictions import read_predictions, write_predictions
from seqplanes.pipeline import ReconstructOptions, fuse, predict

ACCURATE = ReconstructOptions.preset("accurate")
FAST = ReconstructOptions.preset("fast")
VARIANTS = {
    "fast": FAST,
    "fast+adjust": dataclasses.replace(FAST, adjust=AdjustOptions(enabled=True)),
    "accurate": ACCURATE,
    "accurate-no-adjust": dataclasses.replace(ACCURATE, adjust=AdjustOptions(enabled=False)),
    "default": ReconstructOptions(),
    "default+adjust": dataclasses.replace(ReconstructOptions(), adjust=AdjustOptions(enabled=True)),
}


def _frames(path: str, stride: int):
    """``(frames, views or None, used_index)``: a sequence folder with depth through the scene protocol's reader;
    a TUM excerpt (``rgb/``, ``K.txt``, ``poses_at_frames.txt``, no depth) through ``read_frames``, poses only."""
    root = Path(path)
    if (root / "poses_at_frames.txt").exists() and not (root / "depth").exists():
        frames = read_frames(root / "rgb", intrinsics=root / "K.txt", stride=stride,
                             gt_poses_tum=root / "poses_at_frames.txt")
        return frames, None, None
    seq = read_sequence_views(path, stride=stride)
    return seq.used, seq.views, seq.used_index


def _predictions(frames, options: ReconstructOptions, weights: str | None, cache: str | None, key: str):
    """The network and keypoint stage of ``frames`` with the prediction options of ``options`` (read from / saved
    to ``cache`` when given): ``(predictions, weights name, seconds or nan when read)``."""
    predictor, name = jobs.load_predictor(weights)
    path = Path(cache) / f"{key}.npz" if cache else None
    if path is not None and path.exists():
        return read_predictions(path), name, float("nan")
    t0 = time.perf_counter()
    predictions = predict(frames, predictor, dataclasses.replace(options, keep_frame_planes=False))
    elapsed = time.perf_counter() - t0
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_predictions(predictions, path)
    return predictions, name, elapsed


def run(spec: str, variants: list[str], weights: str | None, cache: str | None = None) -> list[dict]:
    path, _, stride = spec.partition(":")
    frames, views, used_index = _frames(path, int(stride or 1))
    rows = []
    for variant in variants:
        stage = "fast" if VARIANTS[variant].verify.poses == "network" else "accurate"  # the prediction options
        key = f"{Path(path).name}_s{int(stride or 1)}_{stage}_{Path(weights).stem if weights else 'shipped'}"
        predictions, name, t_predict = _predictions(frames, FAST if stage == "fast" else ACCURATE, weights, cache,
                                                    key)
        t1 = time.perf_counter()
        scene = fuse(predictions, VARIANTS[variant], frames=frames)
        t_fuse = time.perf_counter() - t1
        depth = scene_depth(scene, views, used_index).as_dict() if views is not None else {"used": {}}
        poses = pose_errors(scene.world_from_cam, frames.gt_world_from_cam)
        rows.append({
            "sequence": path, "stride": int(stride or 1), "frames": scene.num_frames, "variant": variant,
            "weights": name, "ate_m": poses.ate_m if poses else None,
            "rotation_median_deg": poses.rotation_median_deg if poses else None,
            "used_delta1": depth["used"].get("delta1"), "novel_delta1": (depth.get("novel") or {}).get("delta1"),
            "tracks": len(scene.tracks), "predict_s": t_predict, "fuse_s": t_fuse,
            "adjust_s": scene.timings.get("adjust", 0.0), "bundle_s": scene.timings.get("bundle", 0.0),
            "adjust": scene.report.adjust,
        })
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in rows[-1].items()
                          if k not in ("sequence", "weights", "adjust")}), flush=True)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True, help="sequence folders with depth, each as PATH[:STRIDE]")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped ones)")
    ap.add_argument("--json", default=None, help="write every row here")
    ap.add_argument("--cache", default=None, help="keep each sequence's predictions here (re-runs skip the network)")
    args = ap.parse_args(argv)
    rows = [row for spec in args.data for row in run(spec, args.variants.split(","), args.weights, args.cache)]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
