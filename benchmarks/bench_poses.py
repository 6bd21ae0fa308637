"""Pair poses of whole reconstructions by pose source: the network, the keypoints, and the verified choice (auto).

    python benchmarks/bench_poses.py [--modes network,keypoints,auto] [--sequences room,tum,...] [--json F]
        [--synth-video DIR] [--synth-sparse DIR] [--weights NAME]

Each sequence is reconstructed by ``seqplanes.pipeline.reconstruct`` with the shipped weights and each ``--poses``
mode; reported per sequence, over consecutive frames of the chained trajectory (the pair poses, or the bridges that
chaining took around network-posed pairs): rotation error median (deg), translation direction error median (deg),
scale error median (|log(|t| / |t_gt|)| as a percentage), ATE after Sim(3) alignment (metres of the ground truth),
frames posed, pose sources, plane tracks and seconds. ``--synth-video DIR`` adds every sequence folder under DIR
(``seqplanes synth --mode video``, seeds never used in training) as one group, summarised over its pairs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared" / "data" / "real"
TUM = SHARED / "tum_fr3_office_17"
HOLO = SHARED / "hololens_office_a"

SEQUENCES = {
    "room": [dict(path=ROOT / "examples" / "room")],
    "tum": [dict(path=TUM / "rgb", intrinsics=TUM / "K.txt", gt_poses_tum=TUM / "poses_at_frames.txt")],
    "tum_s4": [dict(path=TUM / "rgb", intrinsics=TUM / "K.txt", gt_poses_tum=TUM / "poses_at_frames.txt", stride=4)],
    "holo_s1": [dict(path=HOLO, max_frames=60)],
    "holo_s10": [dict(path=HOLO, stride=10)],
}


def _errors(scene) -> dict:
    from seqplanes import geometry as g
    from seqplanes.eval.trajectory import compare_trajectories

    gt = scene.gt_world_from_cam
    rot, tdir, scale = [], [], []
    for a in range(scene.num_frames - 1):  # consecutive frames of the chained trajectory, as users get it
        T = g.relative_pose(gt[a], gt[a + 1])
        est = g.relative_pose(scene.world_from_cam[a], scene.world_from_cam[a + 1])
        rot.append(float(g.rotation_error_deg(est[:3, :3], T[:3, :3])))
        nt, ne = np.linalg.norm(T[:3, 3]), np.linalg.norm(est[:3, 3])
        if nt > 1e-6 and ne > 1e-9:
            tdir.append(float(g.translation_angle_error_deg(est[:3, 3], T[:3, 3])))
            scale.append(abs(float(np.log(ne / nt))))
    return {"rot": rot, "tdir": tdir, "scale": scale,
            "ate": compare_trajectories(scene.world_from_cam, gt)["ate"] if len(gt) > 1 else 0.0}


def _median(v):
    return float(statistics.median(v)) if v else float("nan")


def run_group(name: str, specs: list[dict], mode: str, predictor, bridge: bool = True, bundle: bool = False) -> dict:
    from seqplanes import pipeline
    from seqplanes.features.verify import VerifyOptions
    from seqplanes.fusion.bundle import BundleOptions
    from seqplanes.io.frames import read_frames

    rot, tdir, scale, ates, sources, tracks, secs, bridges = [], [], [], [], {}, [], [], 0
    for spec in specs:
        kw = {k: (str(v) if isinstance(v, Path) else v) for k, v in spec.items() if k != "path"}
        frames = read_frames(str(spec["path"]), **kw)
        t = time.perf_counter()
        options = pipeline.ReconstructOptions(verify=VerifyOptions(poses=mode, bridge=bridge),
                                              bundle=BundleOptions(enabled=bundle))
        scene = pipeline.reconstruct(frames, predictor, options)
        secs.append(time.perf_counter() - t)
        e = _errors(scene)
        rot += e["rot"]
        tdir += e["tdir"]
        scale += e["scale"]
        ates.append(e["ate"])
        tracks.append(len(scene.tracks))
        bridges += scene.report.bridges or 0
        for k, v in (scene.report.pose_sources or {"network": len(scene.pairs)}).items():
            sources[k] = sources.get(k, 0) + v
    return {"group": name, "mode": mode, "bundle": bundle, "sequences": len(specs), "pairs": len(rot),
            "rot_deg_median": _median(rot), "rot_deg_mean": float(np.mean(rot)) if rot else float("nan"),
            "rot_le_1deg": float(np.mean(np.array(rot) <= 1.0)) if rot else float("nan"),
            "tdir_deg_median": _median(tdir), "scale_err_pct_median": 100 * (np.exp(_median(scale)) - 1),
            "ate_m_median": _median(ates), "pose_sources": sources, "tracks": tracks,
            "bridges": bridges, "seconds_median": _median(secs)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--modes", default="network,keypoints,auto")
    p.add_argument("--sequences", default=",".join(SEQUENCES))
    p.add_argument("--synth-video", metavar="DIR", help="a folder of synthetic video sequence folders")
    p.add_argument("--synth-sparse", metavar="DIR", help="a folder of synthetic sparse sequence folders")
    p.add_argument("--weights", default=None, help="weights name or file (default: the shipped weights)")
    p.add_argument("--no-bridge", action="store_true", help="no bridging pairs (i-2, i) around network-posed pairs")
    p.add_argument("--bundle", default="off", help="keypoint bundle adjustment: off, on, or off,on (both, side by "
                   "side on the same sequences)")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    import pycolmap
    import torch

    from seqplanes.model import weights as W
    from seqplanes.predictors.network import NetworkPredictor

    pycolmap.logging.minloglevel = 2
    torch.set_num_threads(1)
    name = args.weights or W.DEFAULT_WEIGHTS
    predictor = NetworkPredictor(W.load(name), input_size=W.trained_input_size(name))
    groups = {k: SEQUENCES[k] for k in args.sequences.split(",") if k}
    for flag, label in ((args.synth_video, "synth_video"), (args.synth_sparse, "synth_sparse")):
        if flag:
            groups[label] = [dict(path=d) for d in sorted(Path(flag).iterdir()) if (d / "cameras.json").exists()]
    rows = []
    for gname, specs in groups.items():
        for mode, bundle in [(m, b) for m in args.modes.split(",") for b in args.bundle.split(",")]:
            if bundle not in ("off", "on"):
                raise SystemExit(f"--bundle takes off, on or off,on; got {args.bundle!r}")
            r = run_group(gname, specs, mode, predictor, bridge=not args.no_bridge, bundle=bundle == "on")
            rows.append(r)
            mode = mode + ("+ba" if bundle == "on" else "")
            tracks = r["tracks"] if len(r["tracks"]) < 3 else _median(r["tracks"])
            print(f"{gname:12s} {mode:9s} pairs {r['pairs']:3d}  R med {r['rot_deg_median']:6.2f} mean "
                  f"{r['rot_deg_mean']:6.2f} <=1deg {100 * r['rot_le_1deg']:5.1f}%  "
                  f"tdir med {r['tdir_deg_median']:5.1f}  scale err med {r['scale_err_pct_median']:5.1f}%  "
                  f"ATE med {r['ate_m_median']:.3f} m  sources {r['pose_sources']}  bridges {r['bridges']}  "
                  f"tracks {tracks}  "
                  f"{r['seconds_median']:.1f} s", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
