"""Speed of the synthetic engine (frames/s with all ground truth) and the sparse-mode overlap histogram.

Run: ``.venv/bin/python benchmarks/bench_synth.py`` (``--quick`` for a short run). Prints, per room style
(``--styles procedural,catalogue``: both in one run, so the shared machine's load hits both alike) and resolution:
steady-state rendering (colour, depth, plane ids, per-frame planes; textures and baked light warm), end to end
per sequence (room, texture baking, trajectory search, renders, overlaps; amortised over its frames), and the
on-the-fly training dataset on one thread; then the sparse-mode overlap histogram over >= 200 pairs.
Catalogue rooms need an installed catalogue (``make assets``); loading each model the first time is part of
"end to end" for the first rooms only (models are cached per process, as in training).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np

from seqplanes.geometry import intrinsics_from_fov, pair_overlap, relative_pose, rotation_angle
from seqplanes.synth.dataset import SynthFrameDataset
from seqplanes.synth.furnish import build_room, resolve_style
from seqplanes.synth.render import CameraDrift, RoomRenderer, Shutter
from seqplanes.synth.scenes import make_room
from seqplanes.synth.trajectories import NoUsableView, make_trajectory
from seqplanes.synth.writer import render_sequence, sequence_rngs, texel_for


def steady_fps(size, runs: int, frames: int, seed: int = 0, style: str = "procedural",
               catalog=None, shutter: Shutter | None = None) -> list[tuple[float, float]]:
    """Per run: (frames/s, CPU seconds per frame) of ``renderer.render`` over a prepared video trajectory
    (textures warm); ``shutter``: each frame's exposure drawn from it (rays per pixel, motion blur)."""
    W, H = size
    out = []
    run = 0
    while len(out) < runs:
        room_seed, rng, photo = sequence_rngs(seed, run)
        run += 1
        room = build_room(room_seed, style, catalog)
        K = intrinsics_from_fov(65.0, W, H)
        r = RoomRenderer(room, texel=texel_for(K))
        try:
            poses = make_trajectory("video", room, r, K, W, H, frames, rng)
        except NoUsableView:
            continue
        camera = CameraDrift(photo) if style == "catalogue" else None
        for T in poses:  # warm-up: bake the textures this path sees
            r.render(T, K, W, H, photo, camera=camera)
        exposures = (shutter or Shutter()).exposures(rng, K, len(poses))
        t, c = time.perf_counter(), time.process_time()
        for T, e in zip(poses, exposures):
            r.render(T, K, W, H, photo, camera=camera, exposure=e)
        out.append((frames / (time.perf_counter() - t), (time.process_time() - c) / frames))
    return out


def sequence_fps(size, runs: int, frames: int, mode: str, seed: int = 100, style: str = "procedural",
                 catalog=None) -> list[tuple[float, float]]:
    """Per run: (frames/s, CPU seconds per frame) of ``render_sequence`` end to end (new room each run)."""
    out = []
    for run in range(runs):
        t, c = time.perf_counter(), time.process_time()
        render_sequence(seed, run, frames, mode, size, style=style, catalog=catalog)
        out.append((frames / (time.perf_counter() - t), (time.process_time() - c) / frames))
    return out


def dataset_rate(size, samples: int, views_per_room: int = 8, style: str = "procedural") -> tuple[float, float, float]:
    """(samples/s, wall ms and CPU ms per sample) of SynthFrameDataset on one open3d thread, indices in order."""
    ds = SynthFrameDataset(seed=1, length=samples, size=size, views_per_room=views_per_room, nthreads=1, style=style)
    t, c = time.perf_counter(), time.process_time()
    for i in range(samples):
        ds[i]
    dt, dc = time.perf_counter() - t, time.process_time() - c
    return samples / dt, 1000 * dt / samples, 1000 * dc / samples


def sparse_overlaps(n_seq: int, n_frames: int, size=(128, 96), seed: int = 7):
    """Adjacent-pair overlaps and rotations (deg) of ``n_seq`` sparse trajectories (depth-only renders)."""
    W, H = size
    ovs, rots = [], []
    for i in range(n_seq):
        room_seed, rng, _ = sequence_rngs(seed, i)
        room = make_room(room_seed)
        K = intrinsics_from_fov(float(rng.uniform(55, 75)), W, H)
        r = RoomRenderer(room, texel=texel_for(K))
        poses = make_trajectory("sparse", room, r, K, W, H, n_frames, rng)
        depths = [r.probe(T, K, W, H)[0] for T in poses]
        for a in range(n_frames - 1):
            rel = relative_pose(poses[a], poses[a + 1])
            ovs.append(pair_overlap(depths[a], depths[a + 1], K, rel))
            rots.append(math.degrees(float(rotation_angle(rel[:3, :3]))))
    return np.array(ovs), np.array(rots)


def line(what, runs_out):
    fps = [f for f, _ in runs_out]
    cpu = statistics.median(c for _, c in runs_out)
    return (f"{what} {statistics.median(fps):6.1f} frames/s, {1000 * cpu:.0f} CPU-ms/frame "
            f"(median of {len(fps)} runs: {', '.join(f'{x:.1f}' for x in fps)})")


def text_histogram(values: np.ndarray, lo: float, hi: float, bins: int, width: int = 50, fmt="{:.2f}") -> str:
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    scale = width / max(1, counts.max())
    return "\n".join(f"  [{fmt.format(a)}, {fmt.format(b)}) {c:4d} {'#' * int(round(c * scale))}"
                     for a, b, c in zip(edges[:-1], edges[1:], counts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs and pairs (not for reported numbers)")
    ap.add_argument("--styles", default="procedural,catalogue", help="room styles to time, comma-separated "
                    "(default procedural,catalogue; catalogue is left out when no catalogue is installed)")
    ap.add_argument("--sizes", default="256x192,640x480", help="resolutions, comma-separated")
    ap.add_argument("--no-histogram", action="store_true", help="skip the sparse-mode overlap histogram")
    ap.add_argument("--shutter", type=int, default=0, metavar="N", help="also time rendering with N rays per pixel "
                    "and motion blur of up to 3 pixels on half of the frames (synth/train --shutter-samples N "
                    "--motion-blur 3)")
    args = ap.parse_args()
    runs = 2 if args.quick else 5
    print(f"machine: {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f} at start "
          "(other processes share the cores; numbers are medians)")
    sizes = [tuple(int(v) for v in t.split("x")) for t in args.sizes.split(",")]
    for style in args.styles.split(","):
        resolved, catalog = resolve_style(style if style == "procedural" else "auto")
        if resolved != style:
            print(f"{style}: no catalogue installed (make assets), skipped")
            continue
        bench_style(style, catalog, sizes, runs, args.quick, Shutter(args.shutter, 3.0) if args.shutter else None)
    if args.no_histogram:
        return
    n_seq = 6 if args.quick else 20
    ovs, rots = sparse_overlaps(n_seq, 11)
    print(f"\nsparse mode (procedural rooms): {len(ovs)} adjacent pairs ({n_seq} sequences x 10 pairs, 128x96 depth): "
          f"overlap min {ovs.min():.3f} max {ovs.max():.3f} mean {ovs.mean():.3f} median {np.median(ovs):.3f}; "
          f"rotation mean {rots.mean():.1f} max {rots.max():.1f} deg")
    print("overlap histogram:")
    print(text_histogram(ovs, 0.0, 0.6, 12))
    print("relative rotation histogram (deg):")
    print(text_histogram(rots, 0.0, 60.0, 6, fmt="{:.0f}"))


def bench_style(style: str, catalog, sizes, runs: int, quick: bool, shutter: Shutter | None = None) -> None:
    for size in sizes:
        frames = 20 if size[0] <= 320 else 10
        tag = f"{style} {size[0]}x{size[1]}"
        print(line(f"{tag}: rendering with all ground truth,", steady_fps(size, runs, frames, style=style,
                                                                          catalog=catalog)), flush=True)
        if shutter is not None:
            print(line(f"{tag}: the same with {shutter.samples} rays per pixel and motion blur,",
                       steady_fps(size, runs, frames, style=style, catalog=catalog, shutter=shutter)), flush=True)
        print(line(f"{tag}: end to end (room, textures, trajectory, renders, overlaps), 10-frame video,",
                   sequence_fps(size, runs, 10, "video", style=style, catalog=catalog)), flush=True)
    print(line(f"{style} 256x192: end to end, 10-frame sparse,",
               sequence_fps((256, 192), runs, 10, "sparse", style=style, catalog=catalog)))
    rate, ms, cpu = dataset_rate((256, 192), 24 if quick else 64, style=style)
    print(f"{style} 256x192: SynthFrameDataset on one thread {rate:.1f} samples/s ({ms:.1f} ms, {cpu:.1f} CPU-ms "
          "per sample, 8 views per room)", flush=True)


if __name__ == "__main__":
    main()
