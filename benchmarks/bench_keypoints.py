"""SIFT settings for the per-pair keypoint verification: extraction time per frame and adjacent-pair pose accuracy.

    python benchmarks/bench_keypoints.py [--json F]

For each setting (first octave, working resolution, feature count) and each sequence (``examples/room``, the shared
TUM frames, the shared HoloLens office at strides 1 and 10): milliseconds per frame (median, one thread), keypoints
per frame, and the five-point LO-RANSAC pose of every adjacent pair against ground truth (pairs posed, rotation
error median, translation direction error median).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "data" / "real"

SEQUENCES = {
    "room": dict(path=ROOT / "examples" / "room"),
    "tum": dict(path=SHARED / "tum_fr3_office_17" / "rgb", intrinsics=SHARED / "tum_fr3_office_17" / "K.txt",
                gt_poses_tum=SHARED / "tum_fr3_office_17" / "poses_at_frames.txt"),
    "tum_s4": dict(path=SHARED / "tum_fr3_office_17" / "rgb", intrinsics=SHARED / "tum_fr3_office_17" / "K.txt",
                   gt_poses_tum=SHARED / "tum_fr3_office_17" / "poses_at_frames.txt", stride=4),
    "holo_s1": dict(path=SHARED / "hololens_office_a", max_frames=40),
    "holo_s10": dict(path=SHARED / "hololens_office_a", stride=10),
}

SETTINGS = {
    "octave-1_4096": dict(first_octave=-1, max_features=4096),
    "octave0_4096": dict(first_octave=0, max_features=4096),
    "octave0_2048": dict(first_octave=0, max_features=2048),
    "octave-1_half": dict(first_octave=-1, max_features=4096, max_image_size=320),
}


def run(setting: dict, seq: dict) -> dict:
    from seqplanes import geometry as g
    from seqplanes.features.sift import SiftMatcher, SiftOptions
    from seqplanes.io.frames import read_frames

    opts = {k: v for k, v in seq.items() if k != "path"}
    frames = read_frames(seq["path"], **{k: (str(v) if isinstance(v, Path) else v) for k, v in opts.items()})
    sift = SiftMatcher(SiftOptions(**setting))
    K = frames.K
    size = (frames.width, frames.height)
    kps, times = [], []
    for i in range(len(frames)):
        image = frames.images[i]
        t = time.perf_counter()
        kps.append(sift.extract(image))
        times.append(time.perf_counter() - t)
    rot, tdir, posed = [], [], 0
    for i in range(len(frames) - 1):
        m = sift.match(kps[i], kps[i + 1])
        est = sift.relative_pose(kps[i].xy[m[:, 0]], kps[i + 1].xy[m[:, 1]], K, K, size, size)
        if est is None or est.inliers.sum() < 15:
            continue
        posed += 1
        gt = g.relative_pose(frames.gt_world_from_cam[i], frames.gt_world_from_cam[i + 1])
        rot.append(float(g.rotation_error_deg(est.cam_a_from_cam_b[:3, :3], gt[:3, :3])))
        tdir.append(float(g.translation_angle_error_deg(est.cam_a_from_cam_b[:3, 3], gt[:3, 3])))
    # scale times to a 640x480 frame (extraction is about linear in pixels)
    pixel_ratio = 640 * 480 / (frames.width * frames.height)
    return {
        "frames": len(frames), "pairs": len(frames) - 1, "posed": posed,
        "ms_per_frame": 1000 * statistics.median(times),
        "ms_per_640x480": 1000 * statistics.median(times) * pixel_ratio,
        "keypoints": statistics.median(len(k) for k in kps),
        "rot_deg_median": statistics.median(rot) if rot else None,
        "tdir_deg_median": statistics.median(tdir) if tdir else None,
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", help="write the table as JSON")
    p.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated setting names")
    p.add_argument("--sequences", default=",".join(SEQUENCES), help="comma-separated sequence names")
    args = p.parse_args(argv)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    rows = []
    for sname in args.settings.split(","):
        for qname in args.sequences.split(","):
            r = run(SETTINGS[sname], SEQUENCES[qname]) | {"setting": sname, "sequence": qname}
            rows.append(r)
            print(f"{sname:14s} {qname:9s} {r['posed']:3d}/{r['pairs']:3d} posed, R med "
                  f"{r['rot_deg_median'] if r['rot_deg_median'] is None else round(r['rot_deg_median'], 3)} deg, "
                  f"tdir med {r['tdir_deg_median'] if r['tdir_deg_median'] is None else round(r['tdir_deg_median'], 2)}"
                  f" deg, {r['keypoints']:.0f} kp, {r['ms_per_frame']:.0f} ms/frame "
                  f"({r['ms_per_640x480']:.0f} ms per 640x480)", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
