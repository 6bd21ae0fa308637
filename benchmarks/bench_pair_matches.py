"""What keypoints can say about each adjacent pair of a sequence with ground-truth poses: how many SIFT matches there
are, how many of them the true pose explains, and how far the essential-matrix pose is from the truth.

    python benchmarks/bench_pair_matches.py SEQ [--stride N] [--intrinsics K.txt --gt-poses-tum F] [--octave O]
        [--peak-threshold T] [--json FILE]

Per pair: keypoints of frame a, descriptor matches (``SiftMatcher.match``: ratio test, cross check), matches within
1 px Sampson distance of the ground-truth pose (what any estimator could use), essential-matrix inliers, and the
rotation error of the essential-matrix pose, beside the true rotation angle and baseline. A pair with only a few
matches that the truth explains is beyond keypoints: the network's pose decides it (docs/architecture.md).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def pair_rows(frames, options) -> list[dict]:
    """One row per adjacent pair of ``frames`` (``types.Frames`` with ground truth)."""
    from seqplanes import geometry as g
    from seqplanes.features import verify
    from seqplanes.features.sift import SiftMatcher

    sift = SiftMatcher(options)
    octave = options.octave_for(frames.width, frames.height)
    kps = [sift.extract(frames.images[i], octave) for i in range(len(frames.names))]
    K, gt = frames.K, frames.gt_world_from_cam
    rows = []
    for i in range(len(kps) - 1):
        T = g.relative_pose(gt[i], gt[i + 1])
        hyp = sift.hypotheses(kps[i], kps[i + 1], K, K)
        m = hyp.matches
        true = int((verify.sampson_distance(m, K, K, T) < 1.0).sum()) if len(m) else 0
        err = None
        if hyp.essential is not None:
            err = float(g.rotation_error_deg(hyp.essential[:3, :3], T[:3, :3]))
        rows.append({"pair": [i, i + 1], "keypoints": len(kps[i]), "matches": len(m), "true_matches": true,
                     "essential_inliers": int(hyp.essential_inliers.sum()) if hyp.essential is not None else 0,
                     "rot_err_deg": err, "gt_rot_deg": float(np.degrees(g.rotation_angle(T[:3, :3]))),
                     "gt_baseline_m": float(np.linalg.norm(T[:3, 3]))})
    return rows


def main() -> None:
    from seqplanes.features.sift import SiftOptions
    from seqplanes.io.frames import read_frames

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequence", type=Path, help="a sequence folder with poses, or a folder of images")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--max-frames", type=int)
    ap.add_argument("--intrinsics", type=Path)
    ap.add_argument("--gt-poses-tum", type=Path)
    ap.add_argument("--octave", type=int, help="SIFT's first octave (default: SiftOptions.octave_for the size)")
    ap.add_argument("--peak-threshold", type=float, help="SIFT contrast threshold (default: SiftOptions')")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    frames = read_frames(args.sequence, intrinsics=args.intrinsics, gt_poses_tum=args.gt_poses_tum,
                         stride=args.stride, max_frames=args.max_frames)
    if frames.gt_world_from_cam is None:
        sys.exit(f"{args.sequence}: no ground-truth poses (cameras.json poses or --gt-poses-tum)")
    kw = {}
    if args.octave is not None:
        kw.update(first_octave=args.octave, upsample_below_px=0)
    if args.peak_threshold is not None:
        kw["peak_threshold"] = args.peak_threshold
    rows = pair_rows(frames, SiftOptions(**kw))
    print(f"{'pair':>7} {'kp':>5} {'matches':>7} {'true':>5} {'E inl':>5} {'R err':>7} {'gt rot':>6} {'base':>6}")
    for r in rows:
        err = "   -  " if r["rot_err_deg"] is None else f"{r['rot_err_deg']:7.2f}"
        print(f"{r['pair'][0]:3d}-{r['pair'][1]:<3d} {r['keypoints']:5d} {r['matches']:7d} {r['true_matches']:5d} "
              f"{r['essential_inliers']:5d} {err} {r['gt_rot_deg']:6.1f} {r['gt_baseline_m']:6.3f}")
    errs = np.array([180.0 if r["rot_err_deg"] is None else r["rot_err_deg"] for r in rows])
    few = sum(r["true_matches"] < 10 for r in rows)
    print(f"essential-matrix rotation: median {np.median(errs):.2f} deg (no model = 180), <= 1 deg "
          f"{np.mean(errs <= 1):.0%}; pairs with fewer than 10 true matches: {few} of {len(rows)}")
    if args.json:
        args.json.write_text(json.dumps({"sequence": str(args.sequence), "stride": args.stride, "pairs": rows},
                                        indent=1) + "\n")


if __name__ == "__main__":
    main()
