"""Peak memory and speed of reading a long video (issue 26): decoding + frame selection + the kept frames read back.

    python benchmarks/bench_video_memory.py [--frames 1350,2700,5400] [--size 320x240] [--speeds 1,6]
        [--json docs/eval/video_memory.json]

Each video is a synthetic hand-held pan (a camera sweeping back and forth over a large random texture at
``speed`` pixels per frame, drifting up and down), H.264 at 30 fps, ``--frames`` long; a 3-minute phone video is
5400 frames. Each run is a fresh subprocess that calls ``read_frames(video, fov_deg=60)`` (the default selection
by content: a faster pan keeps more frames, 6 px per frame about 1000 of 5400) and then decodes every kept frame
from the cache once; its peak is its ``ru_maxrss``, its baseline the RSS after the imports.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy import ndimage

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, resource, sys, time
import psutil
base = psutil.Process().memory_info().rss
from seqplanes.io.frames import read_frames
from seqplanes.io.video import VideoFrameSource
import av, numpy, PIL.Image  # imported by the reader anyway: counted in the baseline
base = psutil.Process().memory_info().rss
t = time.perf_counter()
frames = read_frames(sys.argv[1], fov_deg=60)
t_read = time.perf_counter() - t
cache = sum(p.stat().st_size for p in frames.images.paths)
t = time.perf_counter()
for i in range(len(frames)):
    frames.images[i]
t_back = time.perf_counter() - t
frames.images.close()
print(json.dumps({"kept": len(frames), "decoded": frames.video.decoded, "dropped": frames.video.dropped,
                  "read_s": t_read, "read_back_s": t_back, "cache_mb": cache / 1e6,
                  "baseline_mb": base / 1e6, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3}))
"""


def texture(height: int = 1000, width: int = 2400, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    luma = ndimage.gaussian_filter(rng.uniform(0, 1, (height, width)), 1.5)
    tint = ndimage.gaussian_filter(rng.uniform(0, 1, (height // 4, width // 4, 3)), (5, 5, 0))
    tint = np.kron(tint, np.ones((4, 4, 1)))[:height, :width]
    luma = (luma - luma.min()) / np.ptp(luma)
    tint = (tint - tint.mean((0, 1))) / np.ptp(tint)
    return np.clip(40 + 170 * luma[..., None] + 120 * tint, 0, 255).astype(np.uint8)


def pan_frames(tex: np.ndarray, n: int, size: tuple[int, int], speed: int):
    """``n`` crops of ``tex`` along a back-and-forth horizontal sweep at ``speed`` px per frame, drifting vertically."""
    w, h = size
    span_x = tex.shape[1] - w
    for i in range(n):
        x = (i * speed) % (2 * span_x)
        x = x if x <= span_x else 2 * span_x - x
        y = int((tex.shape[0] - h) / 2 * (1 + 0.8 * np.sin(i / 150)))
        yield tex[y:y + h, x:x + w]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", default="1350,2700,5400")
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--speeds", default="1,6", help="pan speeds in pixels per frame")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from seqplanes.io.video import write_video

    size = tuple(int(v) for v in args.size.split("x"))
    tex = texture()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-video-") as work:
        for speed in (int(s) for s in args.speeds.split(",")):
            for n in (int(v) for v in args.frames.split(",")):
                clip = write_video(Path(work) / f"pan_{speed}_{n}.mp4", pan_frames(tex, n, size, speed), fps=30,
                                   crf=23)
                r = subprocess.run([sys.executable, "-c", _CHILD, str(clip)], capture_output=True, text=True,
                                   cwd=ROOT, check=True)
                row = {"frames": n, "speed_px": speed, "size": list(size),
                       "video_mb": clip.stat().st_size / 1e6} | json.loads(r.stdout.strip().splitlines()[-1])
                rows.append(row)
                print(f"{n} frames {size[0]}x{size[1]}, pan {speed} px/frame: kept {row['kept']}, peak "
                      f"{row['peak_mb']:.0f} MB (baseline {row['baseline_mb']:.0f} MB), decode + select "
                      f"{row['read_s']:.1f} s ({n / row['read_s']:.0f} frames/s), read back {row['read_back_s']:.1f} "
                      f"s, cache {row['cache_mb']:.1f} MB, dropped {row['dropped']}")
                clip.unlink()
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"runs": rows}, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
