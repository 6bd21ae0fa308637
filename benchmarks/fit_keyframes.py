"""Fit and check the video frame selection (``seqplanes/keyframes.py``) on sequences whose motion is known.

    seqplanes synth -o /tmp/kf --sequences 2 --frames 60 --mode video --size 320x240 --seed 777 --style catalogue
    python benchmarks/fit_keyframes.py /tmp/kf/seq_0000 /tmp/kf/seq_0001 ../shared/data/real/hololens_office_a \
        --json docs/eval/keyframes.json

Every SEQ is a sequence folder with ``depth/`` and a ``world_from_cam`` per frame. Four figures:

* ``motion``: the measure (median displacement of the corners tracked frame to frame from frame ``a``, over the
  image diagonal, ``keyframes.MotionTracker``) against the truth (the median over all pixels of frame ``a`` with
  depth of their displacement into frame ``a + gap``, from the ground-truth depth and poses), gaps 1-7;
* ``spacing``: the true median displacement between frames ``stride`` apart (what a threshold means in frames);
* ``blur``: the sharpness of each frame blurred by a horizontal line of L pixels (a camera pan during the
  exposure) over the median sharpness of the 15 frames before it (what ``blur_ratio`` compares);
* ``duplicates``: the mean absolute grey difference (tracking resolution) between two decodes of one frame written
  twice into an H.264 video, and between consecutive distinct frames.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from seqplanes import geometry as g  # noqa: E402
from seqplanes.io.frames import read_frames  # noqa: E402
from seqplanes.io.keyframes import KeyframeOptions, MotionTracker, mean_difference, sharpness  # noqa: E402

OPTIONS = KeyframeOptions()


def true_motion(frames, a: int, b: int) -> float:
    """Median displacement of frame ``a``'s pixels (with depth) into frame ``b``, over the image diagonal."""
    depth = np.asarray(frames.gt_depth[a])
    h, w = depth.shape
    K = np.array(frames.K, dtype=np.float64)
    K[0] *= w / frames.width
    K[1] *= h / frames.height
    valid = depth > 0
    X = g.depth_to_points(depth, K)[valid]
    b_from_a = g.relative_pose(frames.gt_world_from_cam[b], frames.gt_world_from_cam[a])
    uv_b, _ = g.project_points(K, g.transform_points(b_from_a, X))
    uv_a, _ = g.project_points(K, g.depth_to_points(np.ones_like(depth), K)[valid])
    return float(np.median(np.linalg.norm(uv_b - uv_a, axis=1)) / np.hypot(w, h))


def grey(image: np.ndarray, long_side: int) -> np.ndarray:
    im = Image.fromarray(image).convert("L")
    s = min(1.0, long_side / max(im.size))
    return np.asarray(im.resize((round(im.width * s), round(im.height * s)), Image.BOX), np.float32)


def motion_figures(frames, gaps=range(1, 8), start_step: int = 3) -> dict:
    gaps = range(1, min(max(gaps), len(frames) - 1) + 1)
    rows = []
    for a in range(0, len(frames) - max(gaps), start_step):
        tracker = MotionTracker(grey(frames.images[a], OPTIONS.track_size))
        for b in range(a + 1, a + max(gaps) + 1):
            tracker.update(grey(frames.images[b], OPTIONS.track_size))
            m = tracker.motion
            rows.append((b - a, true_motion(frames, a, b), np.nan if m is None else m, tracker.tracked))
    rows = np.array(rows)
    out = {}
    for gap in gaps:
        r = rows[rows[:, 0] == gap]
        ratio = r[:, 2] / r[:, 1]
        out[str(gap)] = {"pairs": len(r), "true_median": float(np.median(r[:, 1])),
                         "measured_median": float(np.nanmedian(r[:, 2])),
                         "ratio_median": float(np.nanmedian(ratio)), "ratio_q10": float(np.nanquantile(ratio, 0.1)),
                         "ratio_q90": float(np.nanquantile(ratio, 0.9)), "tracked_median": float(np.median(r[:, 3]))}
    return out


def spacing_figures(frames, strides=(1, 2, 3, 5, 10)) -> dict:
    out = {}
    for s in strides:
        if s >= len(frames):
            continue
        m = [true_motion(frames, a, a + s) for a in range(0, len(frames) - s, s)]
        out[str(s)] = {"median": float(np.median(m)), "q10": float(np.quantile(m, 0.1)),
                       "q90": float(np.quantile(m, 0.9))}
    return out


def blur_figures(frames, lengths=(0, 2, 3, 4, 6, 8), window: int = OPTIONS.blur_window) -> dict:
    if len(frames) <= window:
        return {}
    sharp = [sharpness(grey(frames.images[i], OPTIONS.sharp_size)) for i in range(len(frames))]
    ratios = {L: [] for L in lengths}
    for i in range(window, len(frames)):
        ref = float(np.median(sharp[i - window:i]))
        image = np.asarray(frames.images[i], np.float32)
        for L in lengths:
            blurred = ndimage.uniform_filter1d(image, L, axis=1) if L else image
            ratios[L].append(sharpness(grey(np.clip(blurred, 0, 255).astype(np.uint8), OPTIONS.sharp_size)) / ref)
    return {str(L): {"frames": len(r), "median": float(np.median(r)), "q05": float(np.quantile(r, 0.05)),
                     "q95": float(np.quantile(r, 0.95)),
                     "below_blur_ratio": float(np.mean(np.array(r) < OPTIONS.blur_ratio))}
            for L, r in ratios.items()}


def duplicate_figures(frames, work: Path) -> dict:
    from seqplanes.io.video import decode_frames, write_video

    n = min(len(frames), 30)
    path = write_video(work / "twice.mp4", (frames.images[i // 2] for i in range(2 * n)), fps=30)
    greys = []
    for item in decode_frames(path):
        w, h = item.frame.width, item.frame.height
        s = min(1.0, OPTIONS.track_size / max(w, h))
        greys.append(item.frame.reformat(width=round(w * s), height=round(h * s), format="gray",
                                         interpolation="AREA").to_ndarray())
    copies = [mean_difference(greys[2 * i], greys[2 * i + 1]) for i in range(n)]
    distinct = [mean_difference(greys[2 * i + 1], greys[2 * i + 2]) for i in range(n - 1)]
    return {"copies_max": float(np.max(copies)), "copies_median": float(np.median(copies)),
            "distinct_min": float(np.min(distinct)), "distinct_median": float(np.median(distinct)),
            "duplicate_level": OPTIONS.duplicate_level}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequences", nargs="+", help="sequence folders with depth/ and poses")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    report = {"options": {k: getattr(OPTIONS, k) for k in ("min_motion", "max_motion", "min_tracks", "blur_ratio",
                                                           "blur_window", "duplicate_level", "track_size",
                                                           "sharp_size")}, "sequences": {}}
    with tempfile.TemporaryDirectory() as work:
        for seq in args.sequences:
            frames = read_frames(seq)
            name = str(seq)
            r = {"frames": len(frames), "size": [frames.width, frames.height], "motion": motion_figures(frames),
                 "spacing": spacing_figures(frames), "blur": blur_figures(frames),
                 "duplicates": duplicate_figures(frames, Path(work))}
            report["sequences"][name] = r
            print(f"{name} ({len(frames)} frames, {frames.width}x{frames.height})")
            for gap, m in r["motion"].items():
                print(f"  motion gap {gap}: true {m['true_median']:.4f}, measured {m['measured_median']:.4f}, ratio "
                      f"{m['ratio_median']:.2f} [{m['ratio_q10']:.2f}, {m['ratio_q90']:.2f}], tracked "
                      f"{m['tracked_median']:.2f}")
            print("  true spacing by stride: " + ", ".join(f"{s}: {v['median']:.3f}" for s, v in r["spacing"].items()))
            print("  blur ratio by length: " + ", ".join(f"{L} px: {v['median']:.2f} (q95 {v['q95']:.2f}, "
                                                         f"{100 * v['below_blur_ratio']:.0f}% flagged)"
                                                         for L, v in r["blur"].items()))
            d = r["duplicates"]
            print(f"  duplicates: copies max {d['copies_max']:.3f}, distinct min {d['distinct_min']:.3f} "
                  f"(median {d['distinct_median']:.2f}) grey levels")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
