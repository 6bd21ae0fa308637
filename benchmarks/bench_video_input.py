"""A sequence folder as a video, reconstructed from the video and from the folder (issue 26): frames kept, ATE.

    python benchmarks/bench_video_input.py ../shared/data/real/hololens_office_a --out /tmp/holo_video \
        --folder-stride 2 [--rotate 90] [--max-frames N] [--json docs/eval/video_input.json]

Writes ``OUT/clip.mp4`` (H.264, 30 fps, every frame of SEQ/rgb in order) and, with ``--rotate R``, ``OUT/clip_rR.mp4``
(the frames stored turned by -R degrees and tagged with a display rotation of R: how a phone stores portrait video;
read back upright, they are SEQ's frames again), then runs ``seqplanes reconstruct`` with the true K
(``--intrinsics``) on the folder every ``--folder-stride``-th frame and on each video with the default frame
selection (with ``--estimate-k``: each video without ``--intrinsics``, its K estimated as for a user's phone
video). The ATE (Sim(3)-aligned camera centres, ``eval.trajectory.compare_trajectories``) of each run is taken
against ``SEQ/cameras.json``'s poses of the frames it used: by name for the folder, by ``video_frame`` (the frame's
index in the decoded stream = its index in SEQ/rgb) for a video.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from seqplanes.eval.trajectory import compare_trajectories  # noqa: E402
from seqplanes.io.frames import read_frames  # noqa: E402
from seqplanes.io.video import write_video  # noqa: E402


def ate_by_video_frame(scene: dict, gt: np.ndarray) -> dict:
    """Errors of a video run's trajectory against ``gt [N, 4, 4]`` of the frames it chose (``video_frame``)."""
    est = np.array([f["world_from_cam"] for f in scene["frames"]])
    chosen = [f["video_frame"] for f in scene["frames"]]
    return compare_trajectories(est, gt[chosen]) | {"chosen": chosen}


def ate_by_name(scene: dict, names: tuple[str, ...], gt: np.ndarray) -> dict:
    index = {n: i for i, n in enumerate(names)}
    est = np.array([f["world_from_cam"] for f in scene["frames"]])
    chosen = [index[f["name"]] for f in scene["frames"]]
    return compare_trajectories(est, gt[chosen]) | {"chosen": chosen}


def reconstruct(input_path: Path, out: Path, K_file: Path | None, extra: list[str]) -> tuple[dict, float]:
    """``seqplanes reconstruct`` with the true K (``K_file``), or with none (the video's K estimated)."""
    k = ["--intrinsics", str(K_file)] if K_file is not None else []
    cmd = [sys.executable, "-c", "from seqplanes.cli import main; raise SystemExit(main())", "reconstruct",
           str(input_path), *k, "-o", str(out / "scene.glb"), "-q", *extra]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    return json.loads((out / "scene.json").read_text()), time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence", help="a sequence folder with a world_from_cam for every frame")
    ap.add_argument("--out", required=True, help="working folder (videos and scenes)")
    ap.add_argument("--folder-stride", type=int, default=2)
    ap.add_argument("--video-stride", action="store_true", help="also the video at --folder-stride (the folder run's "
                    "frames, through the codec)")
    ap.add_argument("--rotate", type=int, choices=(90, 180, 270), help="also a rotation-tagged copy of the video")
    ap.add_argument("--max-frames", type=int, help="passed to every run")
    ap.add_argument("--no-folder", action="store_true", help="skip the folder run (it does not depend on --crf)")
    ap.add_argument("--crf", type=int, default=18, help="H.264 constant rate factor of the videos (default 18; lower "
                    "is better quality: 10 gave a PSNR of 39.4 dB on the HoloLens frames, 18 36.2 dB)")
    ap.add_argument("--estimate-k", action="store_true", help="run the videos without --intrinsics (as a user with "
                    "nothing else would: K estimated from the kept frames) and report the focal length's error")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seq = read_frames(args.sequence)
    if seq.gt_world_from_cam is None:
        raise SystemExit(f"{args.sequence} has no poses for its frames")
    gt = seq.gt_world_from_cam
    K_file = out / "K.txt"
    K_file.write_text(" ".join(repr(float(v)) for v in (seq.K[0, 0], seq.K[1, 1], seq.K[0, 2], seq.K[1, 2])) + "\n")
    clips = {"video": write_video(out / "clip.mp4", (seq.images[i] for i in range(len(seq))), fps=30, crf=args.crf)}
    if args.rotate:
        k = -args.rotate // 90
        clips[f"video, rotated {args.rotate}"] = write_video(
            out / f"clip_r{args.rotate}.mp4", (np.rot90(seq.images[i], k) for i in range(len(seq))), fps=30,
            rotation_deg=args.rotate, crf=args.crf)
    cap = ["--max-frames", str(args.max_frames)] if args.max_frames else []
    runs = {}
    if not args.no_folder:
        scene, seconds = reconstruct(Path(args.sequence), out / "folder", K_file,
                                     ["--stride", str(args.folder_stride), *cap])
        runs[f"folder, stride {args.folder_stride}"] = {"seconds": seconds, "kept": len(scene["frames"]),
                                                        **ate_by_name(scene, seq.names, gt)}
    jobs = [(label, clip, clip.stem, cap) for label, clip in clips.items()]
    if args.video_stride:
        jobs.append((f"video, stride {args.folder_stride}", clips["video"], "clip_stride",
                     ["--stride", str(args.folder_stride), *cap]))
    for label, clip, name, extra in jobs:
        scene, seconds = reconstruct(clip, out / name, None if args.estimate_k else K_file, extra)
        video = scene["info"]["video"]
        fx = float(np.asarray(scene["K"])[0, 0])
        runs[label] = {"seconds": seconds, "kept": len(scene["frames"]), "decoded": video["decoded"],
                       "dropped": video["dropped"], "rotation_deg": video["rotation_deg"],
                       "size": [scene["width"], scene["height"]], "fx": fx,
                       "fx_error": fx / float(seq.K[0, 0]) - 1, "K_source": scene["info"].get("intrinsics"),
                       **ate_by_video_frame(scene, gt)}
    for label, r in runs.items():
        print(f"{label}: {r['kept']} frames, ATE {r['ate']:.3f} m, rotation median {r['abs_rot_deg_median']:.2f} deg, "
              f"pair rotation median {r['rel_rot_deg_median']:.2f} deg, {r['seconds']:.0f} s"
              + (f" (of {r['decoded']} decoded; dropped {r['dropped']}; turned {r['rotation_deg']} deg; "
                 f"{r['size'][0]}x{r['size'][1]}; fx {r['fx']:.1f}, {100 * r['fx_error']:+.1f}%)" if "decoded" in r
                 else ""))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"sequence": args.sequence, "crf": args.crf, "runs": runs}, indent=1)
                                   + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
