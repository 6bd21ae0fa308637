"""Held-out and real-frame scores of weights files side by side: the table behind every choice of shipped weights.

    python benchmarks/eval_weights.py --weights v2=seqplanes-cpu cat=runs/r1/cat_mix50/pair/weights.safetensors \
        --out runs/r1/scores.json [--pairs 300] [--parallel 2]

For each named weights file, with the network's own poses (``--poses network``: the network alone, as the
training issue's targets are stated):
* synthetic held-out pairs of seed 1000 (never used in training) at 128x96: sparse and video pairs of the
  procedural rooms (the model card's split), sparse pairs of the catalogue rooms;
* the real HoloLens frames (``../shared/data/real/hololens_office_a``, every 5th frame, sensor depth): single-view
  planar depth against the sensor depth (delta1 on covered pixels, AbsRel, coverage) and per-pair rotation error
  (``seqplanes evaluate --data SEQ --scene``);
* what ``reconstruct`` gives users (``--poses auto``) on ``examples/room`` and on the HoloLens frames (every 5th):
  the fused scene's depth in the used views (delta1 with misses failing, AbsRel, coverage), pair rotation, ATE;
* the real TUM frames (``../shared/data/real/tum_fr3_office_17``): per-pair rotation error of whole
  reconstructions (``benchmarks/bench_poses.py --modes network``);
* held-out synthetic scenes (``synth_scene``): ``benchmarks/bench_pipeline.py quality`` on 8 catalogue videos of 30
  frames at 640x480 (seed 2000, never trained on), ``reconstruct`` defaults: mean scene delta1, ATE, pair rotation,
  tracks.

Every evaluation is its own process with one torch thread; ``--parallel`` run at a time. Results already in
``--out`` are kept (the script can be rerun after a stop, or with more weights).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from learning_curve import heldout_row  # benchmarks/ is on sys.path when this script runs

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
HOLO = REAL / "hololens_office_a"

SYNTH = {  # name -> evaluate flags of a synthetic held-out split
    "sparse": ["--mode", "sparse"],
    "video": ["--mode", "video"],
    "cat_sparse": ["--mode", "sparse", "--style", "catalogue"],
}


# bench_pipeline.py quality: 8 held-out catalogue videos of 30 frames at 640x480 (seed 2000), reconstruct defaults
SYNTH_SCENE = ["--style", "catalogue", "--seed", "2000", "--sequences", "8", "--frames-min", "30", "--frames-max", "30",
               "--modes", "video", "--size", "640x480", "--variants", "paper (chain)", "--threads", "1"]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "seqplanes.cli", *args]


def jobs_for(name: str, weights: str, pairs: int, work: Path, room: Path = ROOT / "examples" / "room"
             ) -> list[tuple[str, str, list[str], Path]]:
    """``(weights name, test, command, output JSON)`` of every evaluation of one weights file."""
    out = []
    for split, flags in SYNTH.items():
        f = work / f"{name}_{split}.json"
        out.append((name, split, _cli("evaluate", "--weights", weights, "--synth-seed", "1000", "--pairs", str(pairs),
                                      "--size", "128x96", *flags, "--threads", "1", "-q", "--json", str(f)), f))
    f = work / f"{name}_holo.json"
    out.append((name, "holo", _cli("evaluate", "--weights", weights, "--data", str(HOLO), "--scene", "--stride", "5",
                                   "--poses", "network", "--threads", "1", "-q", "--json", str(f)), f))
    for test, data, stride in (("room_scene", room, "1"), ("holo_scene", HOLO, "5")):
        f = work / f"{name}_{test}.json"  # what reconstruct gives users: keypoint-verified poses (auto)
        out.append((name, test, _cli("evaluate", "--weights", weights, "--data", str(data), "--scene", "--stride",
                                     stride, "--poses", "auto", "--threads", "1", "-q", "--json", str(f)), f))
    f = work / f"{name}_synth_scene.json"  # held-out synthetic scenes as reconstruct makes them (auto poses)
    out.append((name, "synth_scene", [sys.executable, str(ROOT / "benchmarks" / "bench_pipeline.py"), "quality",
                                      "--weights", weights, *SYNTH_SCENE, "--json", str(f)], f))
    f = work / f"{name}_tum.json"
    out.append((name, "tum", [sys.executable, str(ROOT / "benchmarks" / "bench_poses.py"), "--modes", "network",
                              "--sequences", "tum", "--weights", weights, "--json", str(f)], f))
    return out


def row(test: str, data) -> dict:
    """The headline numbers of one evaluation's JSON."""
    if test in SYNTH:
        return heldout_row(data)
    if test == "synth_scene":
        r = data["table"]["video/paper (chain)"]
        return {"scene_delta1": r["scene_delta1"], "scene_abs_rel": r["scene_abs_rel"], "coverage": r["scene_coverage"],
                "rot_median_deg": r["median_deg"], "ate_m": r["ate_mean"], "tracks": r["tracks"]}
    if test.endswith("_scene"):
        used, poses = data["scene_depth"]["used"], data["poses"]
        return {"scene_delta1": used["delta1"], "scene_abs_rel": used["abs_rel"], "coverage": used["coverage"],
                "rot_median_deg": poses["rotation_median_deg"], "ate_m": poses["ate_m"]}
    if test == "holo":
        sv, poses = data["single_view_depth"], data["poses"]
        scale = sv.get("scale") or {}  # absent in scores made before the scale diagnostics
        return {"delta1_covered": sv["delta1_covered"], "abs_rel": sv["abs_rel"], "coverage": sv["coverage"],
                "rot_median_deg": poses["rotation_median_deg"], "delta1_scaled": scale.get("delta1_scaled"),
                "depth_slope": scale.get("depth_slope")}
    return {"rot_median_deg": data[0]["rot_deg_median"], "tdir_median_deg": data[0]["tdir_deg_median"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", nargs="+", required=True, metavar="NAME=WEIGHTS")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--pairs", type=int, default=300)
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--room", type=Path, default=ROOT / "examples" / "room", help="the sequence of room_scene")
    args = ap.parse_args()
    results = json.loads(args.out.read_text()) if args.out.is_file() else {}
    work = Path(tempfile.mkdtemp(prefix="eval-weights-"))
    todo = []
    for spec in args.weights:
        name, _, weights = spec.partition("=")
        todo += [j for j in jobs_for(name, weights or name, args.pairs, work, args.room.resolve())
                 if j[1] not in results.get(name, {})]

    def run(job):
        name, test, cmd, f = job
        env = dict(os.environ, OMP_NUM_THREADS="1")
        r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
        if r.returncode != 0:
            return job, None, r.stderr[-2000:]
        return job, row(test, json.loads(f.read_text())), None

    with ThreadPoolExecutor(args.parallel) as pool:
        for (name, test, _, _), scores, err in pool.map(run, todo):
            if scores is None:
                print(f"{name} {test} failed:\n{err}", file=sys.stderr)
                continue
            results.setdefault(name, {})[test] = scores
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=1) + "\n")
            print(name, test, json.dumps(scores), flush=True)
    print_table(results)


COLUMNS = (("R med", "rot_median_deg", "6.2f"), ("R<=15", "rot_le_15deg", "6.2f"), ("t med", "trans_median_m", "6.2f"),
           ("AP", "ap_1m_30deg", "5.1f"), ("corrF", "corr_f", "6.3f"), ("SC", "sc", "6.3f"),
           ("d1cov", "delta1_covered", "6.3f"), ("AbsRel", "abs_rel", "6.3f"), ("d1scal", "delta1_scaled", "6.3f"),
           ("slope", "depth_slope", "6.2f"), ("scene", "scene_delta1", "6.3f"),
           ("sAbsRel", "scene_abs_rel", "7.3f"), ("cover", "coverage", "6.3f"), ("ATE", "ate_m", "6.3f"))


def _cell(r: dict, key: str, fmt: str) -> str:
    v = r.get(key)
    return format(v, fmt) if isinstance(v, (int, float)) else "-".rjust(len(format(0.0, fmt)))


def print_table(results: dict) -> None:
    print(f"\n{'weights':<12} {'split':<11} " + " ".join(f"{h:>{len(format(0.0, fmt))}}" for h, _, fmt in COLUMNS))
    for name, tests in results.items():
        for test, r in tests.items():
            print(f"{name:<12} {test:<11} " + " ".join(_cell(r, key, fmt) for _, key, fmt in COLUMNS))


if __name__ == "__main__":
    main()
