"""Peak memory of a reconstruction against the number of frames (issue 28): does the streaming window bound memory?

    python benchmarks/bench_long_input_memory.py [--frames 1000,10000] [--stage stream|full] [--size 32x24]
        [--keep-frame-planes] [--code DIR] [--json FILE]

The input is tiny synthetic frames: one short rendered sequence (8 frames, ``--size``) tiled by hard links into
sequences of every length asked (frame ``i`` is frame ``i mod 8``, pose and plane ids included), predicted by the
oracle (``--oracle``: ground-truth planes and poses, no network, no keypoints), so what is measured is what the
pipeline keeps per frame, not a model.

``--stage stream``: ``read_frames`` + ``pipeline.predict`` (the streaming stage; FramePlanes kept only with
``--keep-frame-planes``, which is what ``reconstruct`` did before issue 28 whatever its outputs). ``--stage full``:
the whole ``seqplanes reconstruct SEQ -o OUT/scene.glb --oracle -q`` (fusion and writing included). Each length is
a fresh subprocess; its peak RSS is its ``ru_maxrss`` (``os.wait4``), its baseline the RSS after the imports, its
end the RSS once the stage returned (for ``stream``, with the predictions still alive: what the stage keeps; a
transient peak early in the run hides that growth from the peak at small lengths).
``--code DIR`` runs the children on another checkout (e.g. the code before issue 28) for a before / after table.
The per-frame slopes are the growth of the peak and of the end RSS between consecutive lengths divided by the frames
added.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, sys, time
import psutil
stage, seq, out, keep = sys.argv[1:5]
from seqplanes import cli
from seqplanes.features.verify import VerifyOptions
from seqplanes.io.frames import read_frames
from seqplanes.pipeline import ReconstructOptions, predict
from seqplanes.predictors.oracle import OraclePredictor
base = psutil.Process().memory_info().rss
t = time.perf_counter()
if stage == "stream":
    frames = read_frames(seq)
    options = ReconstructOptions(verify=VerifyOptions(poses="network"), keep_frame_planes=keep == "keep")
    result = predict(frames, OraclePredictor.from_frames(frames), options)  # alive below: what the stage keeps
    rc = 0
else:
    rc = cli.main(["reconstruct", seq, "-o", out, "--oracle", "-q"])
end = psutil.Process().memory_info().rss
print(json.dumps({"rc": rc, "baseline_mb": base / 2**20, "end_mb": end / 2**20, "wall_s": time.perf_counter() - t}))
"""


def tiled_sequence(base: Path, n: int, out: Path) -> Path:
    """``out``: ``n`` frames of the sequence folder ``base``, frame ``i`` a hard link of frame ``i mod len(base)``."""
    if out.exists():
        shutil.rmtree(out)
    (out / "rgb").mkdir(parents=True)
    (out / "planes").mkdir()
    cams = json.loads((base / "cameras.json").read_text())
    frames = []
    for i in range(n):
        f = cams["frames"][i % len(cams["frames"])]
        name = f"{i:06d}.png"
        os.link(base / "rgb" / f["name"], out / "rgb" / name)
        os.link(base / "planes" / f["name"], out / "planes" / name)
        frames.append(dict(f, name=name))
    (out / "cameras.json").write_text(json.dumps(cams | {"frames": frames}))
    shutil.copy(base / "planes.json", out / "planes.json")
    return out


def measure(stage: str, seq: Path, out: Path, keep: bool, code: Path) -> dict:
    """One child run: its JSON line, with its peak RSS (MB) from ``os.wait4``."""
    env = os.environ | {"PYTHONPATH": str(code), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, stage, str(seq), str(out), "keep" if keep else "drop"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=code)
    stdout = proc.stdout.read()
    stderr = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"child failed ({proc.returncode}): {stderr.decode()[-2000:]}")
    return json.loads(stdout.decode().strip().splitlines()[-1]) | {"peak_mb": usage.ru_maxrss / 1024}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="1000,10000", help="comma-separated sequence lengths")
    ap.add_argument("--stage", choices=("stream", "full"), default="stream")
    ap.add_argument("--size", default="32x24", help="frame size WxH of the tiled sequence (default 32x24)")
    ap.add_argument("--keep-frame-planes", action="store_true", help="stream: keep every frame's FramePlanes")
    ap.add_argument("--code", default=str(ROOT), help="checkout the children import seqplanes from")
    ap.add_argument("--data", help="folder for the sequences (default: a new temporary folder)")
    ap.add_argument("--json", help="also write the rows as JSON")
    args = ap.parse_args()
    sys.path.insert(0, str(ROOT))
    from seqplanes.synth.writer import synth_dataset

    w, h = (int(v) for v in args.size.lower().split("x"))
    data = Path(args.data or tempfile.mkdtemp(prefix="seqplanes_long_"))
    base = data / "base"
    if not base.exists():
        synth_dataset(base, sequences=1, frames=8, mode="video", size=(w, h), seed=1)
    base_seq = next(p for p in base.iterdir() if (p / "cameras.json").is_file())
    print(f"# stage {args.stage}, {w}x{h} frames tiled from {base_seq}, code {args.code}"
          + (", FramePlanes kept" if args.stage == "stream" and args.keep_frame_planes else ""))
    print("| frames | wall s | frames / s | RSS after imports MB | peak RSS MB | end RSS MB | peak slope kB / frame "
          "| end slope kB / frame |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for n in (int(v) for v in args.frames.split(",")):
        t = time.perf_counter()
        seq = tiled_sequence(base_seq, n, data / f"tiled_{n}")
        made = time.perf_counter() - t
        row = measure(args.stage, seq, data / f"out_{n}" / "scene.glb", args.keep_frame_planes, Path(args.code))
        row |= {"frames": n, "tiling_s": made}
        slopes = ["" if not rows else f"{(row[k] - rows[-1][k]) * 1024 / (n - rows[-1]['frames']):.1f}"
                  for k in ("peak_mb", "end_mb")]
        rows.append(row)
        print(f"| {n} | {row['wall_s']:.1f} | {n / row['wall_s']:.1f} | {row['baseline_mb']:.0f} | "
              f"{row['peak_mb']:.0f} | {row['end_mb']:.0f} | {slopes[0]} | {slopes[1]} |", flush=True)
        shutil.rmtree(seq)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
