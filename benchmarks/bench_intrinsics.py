"""Focal length from the frames alone (issue 26): the methods tried, their focal error and time, K hidden.

    python benchmarks/bench_intrinsics.py [--json F] [--max-frames 30] [--window 3] [--min-inliers 30]
        [--max-homography-share 0.9] [--max-features 1024] [SEQ ...]

For each sequence (``examples/room``, the shared TUM frames, the shared HoloLens office; K known, hidden from the
estimators) the same keypoints and general pairs (``seqplanes.features.calibration``, at most ``--max-frames`` frames
spread over the sequence) feed each method:

* ``sweep``: the Mendonca-Cipolla essential criterion summed over the pairs' fundamental matrices, swept over f;
* ``sweep + BA`` (what ships): the sweep, then COLMAP's incremental mapper with focal refinement started there,
  kept where it registers most frames and stays near the sweep;
* ``BA from prior``: the mapper alone, started at COLMAP's prior 1.2 x the longer side;
* ``view-graph calibration``: pycolmap's ``calibrate_view_graph`` (GLOMAP's Fetzer focal calibration) from the prior;
* ``EXIF``: not an estimate: the first 3 frames written as JPEGs carrying only ``FocalLengthIn35mmFilm`` (the true
  focal as a phone would write it, rounded to whole millimetres) and read back by ``io.frames``.

Times are wall seconds of each method on top of the shared keypoints and pairs (reported on their own); the machine
is shared, so they vary with its load.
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
# the shared data beside the checkout (a worktree under wt/ finds it one level further up)
SHARED = next((p / "shared" / "data" / "real" for p in ROOT.parents[:2] if (p / "shared").is_dir()),
              ROOT.parent / "shared" / "data" / "real")

SEQUENCES = {
    "room": dict(path=ROOT / "examples" / "room"),
    "tum": dict(path=SHARED / "tum_fr3_office_17" / "rgb", intrinsics=SHARED / "tum_fr3_office_17" / "K.txt"),
    "holo": dict(path=SHARED / "hololens_office_a"),
    "holo_first60": dict(path=SHARED / "hololens_office_a", max_frames=60),
}


def _view_graph_focal(keypoints, pairs, prior, width, height, seed):
    from seqplanes.colmap_runtime import import_pycolmap
    from seqplanes.features.calibration import write_database

    pycolmap = import_pycolmap()
    with tempfile.TemporaryDirectory() as tmp:
        db_path = Path(tmp) / "database.db"
        write_database(db_path, keypoints, pairs, prior, width, height)
        options = pycolmap.ViewGraphCalibrationOptions()
        options.random_seed = seed
        ok = pycolmap.calibrate_view_graph(str(db_path), options)
        db = pycolmap.Database.open(str(db_path))
        focal = float(db.read_all_cameras()[0].params[0])
        db.close()
    return focal if ok else None


def run(name: str, spec: dict, settings: dict) -> dict:
    from seqplanes.colmap_runtime import import_pycolmap
    from seqplanes.features import calibration as cal
    from seqplanes.features.sift import SiftMatcher
    from seqplanes.io.frames import read_frames

    pycolmap = import_pycolmap()
    pycolmap.logging.minloglevel = 2
    frames = read_frames(**spec)
    W, H, true_f = frames.width, frames.height, float(frames.K[0, 0])
    options = cal.CalibrationOptions(**settings)
    t0 = time.perf_counter()
    chosen = cal.spread_indices(len(frames), options.max_frames)
    matcher = SiftMatcher(options.sift)
    keypoints = cal.frame_keypoints(frames.images, chosen, matcher)
    pairs = cal.general_pairs(keypoints, matcher, W, H, options, cal.no_progress)
    shared_s = time.perf_counter() - t0
    prior = 1.2 * max(W, H)
    out = {"sequence": name, "size": [W, H], "true_focal_px": true_f, "frames": len(chosen), "pairs": len(pairs),
           "keypoints_and_pairs_s": round(shared_s, 2), "methods": {}}

    def record(method, fn):
        t = time.perf_counter()
        try:
            focal, note = fn()
        except cal.InputError as e:
            focal, note = None, str(e)
        err = None if focal is None else 100 * (focal - true_f) / true_f
        out["methods"][method] = {"focal_px": focal, "error_percent": None if err is None else round(err, 2),
                                  "seconds": round(time.perf_counter() - t, 2), "note": note}

    def sweep():
        f, spread, inside = cal.sweep_focal([p.geometry.F for p in pairs], [len(p.geometry.inlier_matches)
                                            for p in pairs], W, H, seed=options.seed)
        return f, f"spread {100 * spread:.1f}%, inside {inside}"

    def shipped():
        e = cal.estimate_intrinsics(frames.images, W, H, options)
        return e.focal_px, f"{e.method}, registered {e.registered}/{e.frames}, spread {100 * e.spread:.1f}%"

    def mapper_from_prior():
        f, registered = cal.mapper_focal(keypoints, pairs, prior, W, H, options.seed)
        return f, f"registered {registered}/{len(chosen)}"

    def exif():
        from PIL import Image

        from seqplanes.io.frames import FULL_FRAME_DIAGONAL_MM

        f35 = round(true_f * FULL_FRAME_DIAGONAL_MM / np.hypot(W, H))
        ex = Image.Exif()
        ex.get_ifd(0x8769)[0xA405] = f35  # FocalLengthIn35mmFilm
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(3):
                Image.fromarray(frames.images[i]).save(Path(tmp) / f"{i}.jpg", exif=ex.tobytes(), quality=95)
            read = read_frames(tmp)
        return float(read.K[0, 0]), read.intrinsics_source

    record("sweep", sweep)
    record("sweep + BA (shipped; time includes its own keypoints)", shipped)
    record("BA from prior", mapper_from_prior)
    record("view-graph calibration", lambda: (_view_graph_focal(keypoints, pairs, prior, W, H, options.seed), ""))
    record("EXIF (not an estimate)", exif)
    return out


def main(argv=None) -> int:
    from seqplanes.features.sift import SiftOptions

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sequences", nargs="*", help=f"of {sorted(SEQUENCES)} (default: all)")
    ap.add_argument("--max-frames", type=int, default=30)
    ap.add_argument("--window", type=int, default=3)
    ap.add_argument("--min-inliers", type=int, default=30)
    ap.add_argument("--max-homography-share", type=float, default=0.9)
    ap.add_argument("--max-features", type=int, default=1024)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    results = []
    for name in args.sequences or list(SEQUENCES):
        settings = dict(max_frames=args.max_frames, window=args.window, min_inliers=args.min_inliers,
                        max_homography_share=args.max_homography_share,
                        sift=SiftOptions(max_features=args.max_features, num_threads=2))
        r = run(name, SEQUENCES[name], settings)
        results.append(r)
        print(f"{name} ({r['size'][0]}x{r['size'][1]}, true f {r['true_focal_px']:.1f} px, {r['frames']} frames, "
              f"{r['pairs']} general pairs, keypoints + pairs {r['keypoints_and_pairs_s']:.1f} s)")
        for method, m in r["methods"].items():
            err = "no estimate" if m["error_percent"] is None else f"{m['error_percent']:+.2f}%"
            print(f"  {method:58s} {err:>12s}  {m['seconds']:6.2f} s  {m['note']}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
