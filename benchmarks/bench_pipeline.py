"""Benchmarks of seqplanes.pipeline.reconstruct: scaling in time and memory, the encode-once saving, and the
quality table of a trained model on held-out synthetic sequences.

    python benchmarks/bench_pipeline.py scaling [--predictor oracle|network] [--frames 10,50,200] [--size 256x192]
    python benchmarks/bench_pipeline.py encode-once [--frames 10] [--size 256x192] [--preset cpu]
    python benchmarks/bench_pipeline.py quality --weights NAME_OR_PATH [--sequences 10] [--frames-min 10]
        [--frames-max 30] [--modes video,sparse] [--style procedural|catalogue] [--variants "paper (chain),accurate"]
        [--json F]

``quality`` reports, beside pose and track scores, the scene depth of every reconstruction on its own views
(``seqplanes.eval.scene_depth``: the fused meshes ray-cast into the ground-truth views after the trajectory alignment;
delta1 with misses failing, coverage, AbsRel).

Every scaling run is a fresh subprocess, so its peak RSS (``ru_maxrss``) and traced peak are its own. On a shared
machine run the other commands with ``OPENBLAS_NUM_THREADS=1`` (the scaling runs set it themselves).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from seqplanes.eval.options import ALIGNMENTS, DEFAULT_ALIGNMENT  # noqa: E402  (names only: no torch)


def _size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def _make_sequence(folder: Path, n: int, size: tuple[int, int], mode: str = "video", seed: int = 0, index: int = 0):
    from seqplanes.synth.writer import render_sequence, write_sequence

    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "cameras.json").exists():
        write_sequence(render_sequence(seed, index, n, mode, size), folder)
    return folder


def _network_predictor(weights: str | None, preset: str, size: tuple[int, int]):
    import torch

    from seqplanes.model import weights as W
    from seqplanes.model.config import ModelConfig
    from seqplanes.model.network import Network
    from seqplanes.predictors.network import NetworkPredictor

    if weights:
        network = W.load(weights)
    else:
        torch.manual_seed(0)
        network = Network(ModelConfig.preset(preset))
    return NetworkPredictor(network, input_size=size)


# --------------------------------------------------------------------------------------------------
# scaling: one reconstruct per fresh process
# --------------------------------------------------------------------------------------------------


def _run_one(args) -> None:
    """(subprocess) reconstruct the first ``n`` frames of ``seq`` and print one JSON line of measurements."""
    import psutil
    import torch

    from seqplanes.fusion.refine import RefineOptions
    from seqplanes.io.frames import read_frames
    from seqplanes.pipeline import ReconstructOptions, reconstruct
    from seqplanes.predictors.oracle import OraclePredictor

    torch.set_num_threads(args.threads)
    frames = read_frames(args.seq, max_frames=args.n)
    if args.predictor == "oracle":
        predictor = OraclePredictor.from_frames(frames)
    else:
        predictor = _network_predictor(args.weights, args.preset, _size(args.size))
    options = ReconstructOptions(keep_frame_planes=not args.drop_frame_planes,
                                 refine=RefineOptions(enabled=args.refine))
    proc = psutil.Process()
    rss_before = proc.memory_info().rss
    peak = [rss_before]
    stop = threading.Event()

    def sample():  # ru_maxrss is the process' lifetime peak (imports included); this is reconstruct's own
        while not stop.wait(0.005):
            peak[0] = max(peak[0], proc.memory_info().rss)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    if args.tracemalloc:
        import tracemalloc

        tracemalloc.start()
    t0 = time.perf_counter()
    scene = reconstruct(frames, predictor, options)
    wall = time.perf_counter() - t0
    stop.set()
    sampler.join()
    peak[0] = max(peak[0], proc.memory_info().rss)
    out = {"n": len(frames), "wall_s": wall, "timings": scene.timings, "tracks": len(scene.tracks),
           "rss_before_mb": rss_before / 2**20, "rss_peak_during_mb": peak[0] / 2**20,
           "ru_maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if args.tracemalloc:
        out["traced_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
    print(json.dumps(out))


def _subprocess(args, n: int, seq: Path, tracemalloc: bool, drop: bool) -> dict:
    cmd = [sys.executable, __file__, "_run", "--seq", str(seq), "--n", str(n), "--predictor", args.predictor,
           "--size", args.size, "--preset", args.preset, "--threads", str(args.threads)]
    cmd += ["--weights", args.weights] if args.weights else []
    cmd += ["--tracemalloc"] if tracemalloc else []
    cmd += ["--drop-frame-planes"] if drop else []
    cmd += ["--refine"] if args.refine else []
    # BLAS threads as many as torch threads: OpenBLAS spinning on a loaded 2-core machine slowed scipy's lsmr
    # (the global adjustment, since removed) tenfold in our runs
    env = os.environ | {v: str(args.threads) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    res = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT, env=env)
    return json.loads(res.stdout.strip().splitlines()[-1])


def scaling(args) -> None:
    ns = [int(v) for v in args.frames.split(",")]
    size = _size(args.size)
    data = Path(args.data or tempfile.mkdtemp(prefix="seqplanes_bench_"))
    seq = data / f"video_{max(ns)}_{size[0]}x{size[1]}"
    t0 = time.perf_counter()
    _make_sequence(seq, max(ns), size)
    print(f"# sequence {seq} ({max(ns)} frames, {size[0]}x{size[1]}, video) ready in {time.perf_counter() - t0:.1f} s")
    print(f"# predictor {args.predictor}" + (f" ({args.weights or 'random ' + args.preset})"
                                            if args.predictor == "network" else "")
          + f", {args.threads} torch threads, refine={args.refine}")
    print("| frames | wall s | s / frame | read s | encode s | summarize s | pair s | fusion s | tracks "
          "| RSS before MB | RSS peak MB (FramePlanes kept) | RSS peak MB (not kept, traced run) "
          "| traced peak MB (kept) | traced peak MB (not kept) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for n in ns:
        timed = _subprocess(args, n, seq, tracemalloc=False, drop=False)
        traced = {} if args.no_trace else _subprocess(args, n, seq, tracemalloc=True, drop=False)
        traced_drop = {} if args.no_trace else _subprocess(args, n, seq, tracemalloc=True, drop=True)
        tm = timed["timings"]
        fusion = sum(tm.get(k, 0.0) for k in ("chain", "tracks", "reassociate", "extents"))
        rows.append({"timed": timed, "traced": traced, "traced_drop": traced_drop})
        pair = tm.get("pair", 0) + tm.get("refine", 0)
        nan = float("nan")
        print(f"| {n} | {timed['wall_s']:.2f} | {timed['wall_s'] / n:.4f} | {tm.get('read', 0):.2f} | "
              f"{tm.get('encode', 0):.2f} | {tm.get('summarize', 0):.2f} | {pair:.2f} | {fusion:.2f} | "
              f"{timed['tracks']} | {timed['rss_before_mb']:.0f} | {timed['rss_peak_during_mb']:.0f} | "
              f"{traced_drop.get('rss_peak_during_mb', nan):.0f} | {traced.get('traced_peak_mb', nan):.1f} | "
              f"{traced_drop.get('traced_peak_mb', nan):.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1, default=str))


# --------------------------------------------------------------------------------------------------
# encode once vs twice per pair
# --------------------------------------------------------------------------------------------------


def encode_once(args) -> None:
    import torch

    from seqplanes import geometry
    from seqplanes.io.frames import read_frames
    from seqplanes.predictors.network import resize_image

    torch.set_num_threads(args.threads)
    size = _size(args.size)
    data = Path(args.data or tempfile.mkdtemp(prefix="seqplanes_bench_"))
    seq = _make_sequence(data / f"video_{args.frames}_{size[0]}x{size[1]}", args.frames, size)
    frames = read_frames(seq)
    pred = _network_predictor(args.weights, args.preset, size)
    net = pred.network
    n = len(frames)
    images = [frames.images[i] for i in range(n)]

    def streaming():  # what reconstruct does: n encodes, n - 1 pair heads
        prev = None
        for i in range(n):
            planes, enc = pred.encode(i, images[i], frames.K)
            if prev is not None:
                pred.pair(i - 1, prev[1], i, enc, prev[0], planes)
            prev = (planes, enc)

    def naive_separate():  # every pair encodes both of its frames: 2 (n - 1) encodes
        for i in range(n - 1):
            pa, ea = pred.encode(i, images[i], frames.K)
            pb, eb = pred.encode(i + 1, images[i + 1], frames.K)
            pred.pair(i, ea, i + 1, eb, pa, pb)

    K_net = torch.as_tensor(geometry.scale_intrinsics(frames.K, size[0] / frames.width, size[1] / frames.height),
                            dtype=torch.float32)[None]

    def naive_forward():  # Network.forward on both views of each pair (one batch of two through the backbone)
        with torch.no_grad():
            for i in range(n - 1):
                net(resize_image(images[i], size), K_net, resize_image(images[i + 1], size), K_net)

    def interleaved(fns: dict, reps: int) -> dict:
        """Per schedule (min, median) seconds over ``reps`` rounds, the schedules alternating within each round
        so that load from other processes on a shared machine hits them alike; one warm-up round first."""
        times = {k: [] for k in fns}
        for r in range(reps + 1):
            keys = list(fns)[r % len(fns):] + list(fns)[: r % len(fns)]
            for k in keys:
                t0 = time.perf_counter()
                fns[k]()
                if r:
                    times[k].append(time.perf_counter() - t0)
        return {k: (min(v), statistics.median(v)) for k, v in times.items()}

    x = resize_image(images[0], size)
    with torch.no_grad():
        e = net.encode(x, K_net)
        calls = interleaved({"encode": lambda: net.encode(x, K_net), "pair": lambda: net.pair(e, e)}, 10)
    t = interleaved({"streaming": streaming, "separate": naive_separate, "forward": naive_forward}, args.reps)
    s = t["streaming"][0]
    print(f"# {args.preset if not args.weights else args.weights} network, {size[0]}x{size[1]}, {n} frames, "
          f"{args.threads} threads; min (median) of {args.reps} interleaved rounds after a warm-up")
    print(f"network.encode {calls['encode'][0] * 1e3:.1f} ({calls['encode'][1] * 1e3:.1f}) ms, network.pair "
          f"{calls['pair'][0] * 1e3:.2f} ({calls['pair'][1] * 1e3:.2f}) ms per call (10 calls each)")
    print("| schedule | encodes | wall s min (median) | min vs streaming |")
    print("|---|---|---|---|")
    for key, label, encodes in (("streaming", "streaming (encode once, reconstruct's loop)", n),
                                ("separate", "naive: two encodes per pair", 2 * (n - 1)),
                                ("forward", "naive: Network.forward(a, b) per pair (2-image batch)", 2 * (n - 1))):
        lo, med = t[key]
        print(f"| {label} | {encodes} | {lo:.2f} ({med:.2f}) | {lo / s:.2f}x |")


# --------------------------------------------------------------------------------------------------
# quality table of a trained model on held-out synthetic sequences
# --------------------------------------------------------------------------------------------------

VARIANTS = {  # a named option set (pipeline.PRESETS), or {ReconstructOptions field: its option fields} over defaults
    "paper (chain)": {},
    "+ refine": {"refine": {"enabled": True}},
    "no bundle": {"bundle": {"enabled": False}},
    "bundle (planes as predicted)": {"bundle": {"rescale_planes": False}},
    "bundle (one factor per frame)": {"bundle": {"min_plane_points": 0}},
    "bundle (planes with 5 points rescaled alone)": {"bundle": {"min_plane_points": 5}},
    "accurate": "accurate",
    "keep single-frame planes": {"merge": {"drop_unconfirmed": False}},
    "no multiview": {"multiview": {"enabled": False}},
    "multiview reach 0.15": {"multiview": {"reach": 0.15}},
    "no carving": {"visibility": {"carve": False}},
    "see-through share 0.6": {"visibility": {"max_share": 0.6}},
    "see-through share 1": {"visibility": {"max_share": 1.0}},
    "carve ratio 1.25": {"visibility": {"carve_ratio": 1.25}},
    "carve ratio 1.05": {"visibility": {"carve_ratio": 1.05}},
    "multiview reach 0.2": {"multiview": {"reach": 0.2}},
    "track window 1": {"sift": {"track_window": 1}},
    "track window 3": {"sift": {"track_window": 3}},
    "track window 4 turn 15": {"sift": {"track_window": 4}, "bundle": {"max_track_rotation_deg": 15.0}},
    "no rotation tracks": {"bundle": {"rotation_tracks": False}},
    "scale from depth": {"bundle": {"scale_from": "depth"}},
    "rotation run 6": {"bundle": {"rotation_run": 6}},
    # the bundle adjustment's start rotations averaged (BundleOptions.average_rotations)
    **{f"average rotations {m}": {"bundle": {"average_rotations": m}} for m in ("never", "slow", "always")},
    **{f"restart margin {m}": {"bundle": {"restart_margin": m}} for m in (0.95, 1.0)},
    "multiview offsets 16": {"multiview": {"offsets": (1, 2, 3, 4, 6, 8, 12, 16)}},
    **{f"multiview samples {n}": {"multiview": {"samples": n}} for n in (32, 48)},
    "multiview width 256": {"multiview": {"width": 256}},
    **{f"multiview alternative {c}": {"multiview": {"alt_choice": c}} for c in ("greedy", "margin", "max")},
    **{f"min area {a}": {"extent": {"min_area_m2": a}} for a in (0, 0.05, 0.1, 0.15, 0.2)},
    **{f"min area unscored {a}": {"extent": {"min_area_unscored_m2": a}} for a in (0, 0.02, 0.05)},
    **{f"min std {m:g}": {"multiview": {"min_std": m}} for m in (0.015, 0.02)},
    **{f"depth ratio {r:g}": {"extent": {"max_depth_ratio": r}} for r in (0.0, 3.0, 4.0, 6.0)},
    "single frame between kept": {"visibility": {"single_frame_between_scored": False}},
    **{f"min gain {m}": {"multiview": {"min_gain": m}} for m in (0.0, 0.01, 0.03)},
    "no bundle, no multiview": {"bundle": {"enabled": False}, "multiview": {"enabled": False}},
    **{f"carve window {w}": {"visibility": {"carve_window": n}} for w, n in (("8", 8), ("16", 16), ("all", None))},
    **{f"carve views {k}": {"visibility": {"carve_min_views": k}} for k in (2, 3)},
    # SIFT's contrast threshold (SiftOptions.peak_threshold, benchmarks/bench_sift_threshold.py)
    **{f"sift peak {t}": {"sift": {"peak_threshold": float(t)}} for t in ("6.67e-3", "3.33e-3", "2.22e-3")},
    # the frame's other normals within 15 deg of one already taken are one hypothesis of the multi-view search
    "multiview unique normals 15": {"multiview": {"alt_unique_deg": 15.0}},
    "multiview all normals": {"multiview": {"alt_unique_deg": 0.0}},
    # a frame with fewer than two source views within 15% of its depth takes them within 20% (0: never)
    **{f"multiview wide baseline {a}": {"multiview": {"wide_baseline": a / 100}} for a in (0, 20)},
    # a plane whose two farthest source views miss half its patches searched against all of them (0: kept as it is)
    **{f"search fallback {k}": {"multiview": {"search_fallback": bool(k)}} for k in (0, 1)},
    # a run of network-posed pairs spanned by a keypoint pair from the frames before it (VerifyOptions.gap_*)
    **{f"gap bridge {k}": {"verify": {"gap_bridge_frames": k}} for k in (0, 16)},
    # the finished tracks of one surface joined (MergeOptions.join_max_angle_deg; 0: never)
    **{f"join coplanar {a}": {"merge": {"join_max_angle_deg": float(a), "join_max_offset_m": a / 100,
                                        "join_max_gap_m": 0.1 if a < 10 else 0.15}} for a in (0, 8, 10)},
    # the whole-track free-space drop also needs as many seeing-through frames as observing ones (0: the samples)
    **{f"through frames {r:g}": {"visibility": {"through_frames": r}} for r in (0.0, 1.0)},
}


def _variant_options(name: str):
    import dataclasses

    from seqplanes.pipeline import ReconstructOptions

    v = VARIANTS[name]
    if isinstance(v, str):
        return ReconstructOptions.preset(v)
    base = ReconstructOptions()
    return dataclasses.replace(base, **{k: dataclasses.replace(getattr(base, k), **f) for k, f in v.items()})


def quality(args) -> None:
    import torch

    from seqplanes import geometry
    from seqplanes.eval.metrics import relative_pose_errors, rotation_stats, translation_stats
    from seqplanes.eval.scene_depth import scene_depth
    from seqplanes.eval.tracks import gt_ids_by_iou, track_scores
    from seqplanes.eval.trajectory import compare_trajectories
    from seqplanes.pipeline import PREDICTION_FIELDS, fuse, predict
    from seqplanes.predictors.oracle import OraclePredictor
    from seqplanes.synth.assets import find_catalog
    from seqplanes.synth.writer import render_sequence
    from seqplanes.types import Frames

    torch.set_num_threads(args.threads)
    size = _size(args.size)
    if args.weights == "oracle":
        predictor = None
    else:  # the network at the size its weights were trained at, as `reconstruct` runs it (or --input-size)
        from seqplanes.jobs import load_predictor

        predictor, _ = load_predictor(args.weights, input_size=_size(args.input_size) if args.input_size else None)
    variants = args.variants.split(",")
    aligns = args.align.split(",")
    if any(a not in ALIGNMENTS for a in aligns):
        raise SystemExit(f"unknown --align {aligns}; choose from {', '.join(ALIGNMENTS)}")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown --variants {unknown}; choose from {', '.join(VARIANTS)}")
    catalog = find_catalog(required=True) if args.style == "catalogue" else None
    results = {}
    rng = np.random.default_rng(args.seed)
    for mode in args.modes.split(","):
        for s in range(args.sequences):
            n = int(rng.integers(args.frames_min, args.frames_max + 1))
            seq = render_sequence(args.seed, 10_000 + s, n, mode, size, style=args.style, catalog=catalog)
            frames = Frames(images=[f.image for f in seq.frames], names=tuple(f"{i:06d}.png" for i in range(n)),
                            K=seq.K, width=seq.width, height=seq.height, gt_world_from_cam=seq.world_from_cam,
                            gt_depth=[f.depth for f in seq.frames])
            planes = {p["id"]: (np.array(p["normal"]), p["offset"]) for p in seq.room.plane_table()}
            pred = predictor or OraclePredictor(
                [f.plane_ids for f in seq.frames], planes, seq.world_from_cam, seq.K, min_area=16,
                pose_noise_m=args.pose_noise_m, pose_noise_deg=args.pose_noise_deg,
                plane_noise_deg=args.plane_noise_deg, plane_noise_m=args.plane_noise_m,
                wrong_match_fraction=args.wrong_matches, seed=s)
            gt_planes_seen = len({int(i) for f in seq.frames for i, a in zip(f.ids, f.areas) if a >= 16})
            predicted = {}  # variants that differ in fusion only share one prediction of the sequence
            for name in variants:
                options = _variant_options(name)
                key = repr([getattr(options, f) for f in PREDICTION_FIELDS])
                if key not in predicted:
                    predicted[key] = predict(frames, pred, options)
                scene = fuse(predicted[key], options, frames=frames)
                gt = seq.world_from_cam
                ate = compare_trajectories(scene.world_from_cam, gt)["ate"]
                adj = [(p.a, p.b) for p in scene.pairs if p.b == p.a + 1]
                est_rel = np.stack([geometry.relative_pose(scene.world_from_cam[a], scene.world_from_cam[b])
                                    for a, b in adj])
                gt_rel = np.stack([geometry.relative_pose(gt[a], gt[b]) for a, b in adj])
                t_err, r_err = relative_pose_errors(est_rel, gt_rel)
                gt_ids = [gt_ids_by_iou(fp.segmentation, fp.num_planes, seq.frames[i].plane_ids)
                          for i, fp in enumerate(scene.frame_planes)]
                ts = track_scores(scene.tracks, gt_ids)
                by_align = {a: scene_depth(scene, frames, alignment=a).used for a in aligns}
                depth = by_align[aligns[0]]
                r = results.setdefault((mode, name), {"ate": [], "t": [], "r": [], "purity": [], "completeness": [],
                                                      "tracks": [], "tracks_multi": [], "gt_planes": [], "time": [],
                                                      "scene_delta1": [], "scene_coverage": [], "scene_abs_rel": [],
                                                      **{f"scene_delta1_{a}": [] for a in aligns}})
                for a, d in by_align.items():
                    r[f"scene_delta1_{a}"].append(d.delta1)
                r["scene_delta1"].append(depth.delta1)
                r["scene_coverage"].append(depth.coverage)
                r["scene_abs_rel"].append(np.nan if depth.abs_rel is None else depth.abs_rel)
                r["ate"].append(ate)
                r["t"].extend(t_err.tolist())
                r["r"].extend(r_err.tolist())
                r["purity"].append(ts["purity"])
                r["completeness"].append(ts["completeness"])
                r["tracks"].append(ts["num_tracks"])
                r["tracks_multi"].append(ts["num_tracks_multi"])
                r["gt_planes"].append(gt_planes_seen)
                r["time"].append(scene.timings["total"])
            print(f"# {mode} sequence {s} ({n} frames) done", file=sys.stderr)
    noise = (f" with pose noise {args.pose_noise_deg} deg / {args.pose_noise_m} m per axis, plane noise "
             f"{args.plane_noise_deg} deg / {args.plane_noise_m} m, {args.wrong_matches:.0%} wrong matches"
             if args.weights == "oracle" else "")
    print(f"# weights {args.weights}{noise}; {args.sequences} held-out sequences per mode (synth seed {args.seed}, "
          f"indices 10000+), {args.frames_min}-{args.frames_max} frames, {size[0]}x{size[1]}")
    print("| mode | variant | ATE m (mean / median) | pair t med m | pair R med deg | R <= 10 deg | purity | "
          "completeness | tracks (seen twice) | GT planes | scene delta1 | scene coverage | scene AbsRel | s / seq |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    table = {}
    for (mode, name), r in results.items():
        ts_, rs_ = translation_stats(np.array(r["t"])), rotation_stats(np.array(r["r"]))
        row = {"ate_mean": float(np.mean(r["ate"])), "ate_median": float(np.median(r["ate"])), **ts_, **rs_,
               "purity": float(np.nanmean(r["purity"])), "completeness": float(np.nanmean(r["completeness"])),
               "tracks": float(np.mean(r["tracks"])), "tracks_multi": float(np.mean(r["tracks_multi"])),
               "gt_planes": float(np.mean(r["gt_planes"])), "seconds": float(np.mean(r["time"])),
               "scene_delta1": float(np.mean(r["scene_delta1"])), "scene_coverage": float(np.mean(r["scene_coverage"])),
               "scene_abs_rel": float(np.nanmean(r["scene_abs_rel"])),
               **{f"scene_delta1_{a}": float(np.mean(r[f"scene_delta1_{a}"])) for a in aligns},
               "scene_delta1_per_sequence": {a: [float(v) for v in r[f"scene_delta1_{a}"]] for a in aligns}}
        table[f"{mode}/{name}"] = row
        print(f"| {mode} | {name} | {row['ate_mean']:.3f} / {row['ate_median']:.3f} | {row['median_m']:.3f} | "
              f"{row['median_deg']:.2f} | {100 * row['le_10deg']:.0f}% | {row['purity']:.3f} | "
              f"{row['completeness']:.3f} | {row['tracks']:.1f} ({row['tracks_multi']:.1f}) | {row['gt_planes']:.1f} | "
              f"{row['scene_delta1']:.3f} | {row['scene_coverage']:.3f} | {row['scene_abs_rel']:.3f} | "
              f"{row['seconds']:.1f} |")
    if len(aligns) > 1:  # the scene figure under each trajectory alignment (eval.scene_depth), per sequence
        print(f"\n| mode | variant | {' | '.join(f'scene delta1 ({a}): mean, per sequence' for a in aligns)} |")
        print("|---|---|" + "---|" * len(aligns))
        for key, row in table.items():
            cells = [f"{row[f'scene_delta1_{a}']:.3f}: "
                     + " ".join(f"{v:.2f}" for v in row["scene_delta1_per_sequence"][a]) for a in aligns]
            print(f"| {' | '.join(key.split('/', 1))} | {' | '.join(cells)} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "table": table}, indent=1))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("scaling", "_run", "encode-once", "quality"):
        s = sub.add_parser(name)
        s.add_argument("--size", default="256x192")
        s.add_argument("--threads", type=int, default=int(os.environ.get("SEQPLANES_THREADS", 1)),
                       help="torch threads (1: timings on a shared 2-core machine are stable only with 1)")
        s.add_argument("--weights", default=None, help="weights name or file (network predictor); 'oracle' in quality")
        s.add_argument("--preset", default="cpu", help="random-weight network preset when --weights is not given")
        s.add_argument("--data", default=None, help="folder to keep generated sequences in")
        s.add_argument("--json", default=None)
        if name in ("scaling", "_run"):
            s.add_argument("--predictor", choices=("oracle", "network"), default="oracle")
            s.add_argument("--refine", action="store_true")
        if name == "scaling":
            s.add_argument("--frames", default="10,50,200")
            s.add_argument("--no-trace", action="store_true", help="skip the tracemalloc runs")
        if name == "_run":
            s.add_argument("--seq", required=True)
            s.add_argument("--n", type=int, required=True)
            s.add_argument("--tracemalloc", action="store_true")
            s.add_argument("--drop-frame-planes", action="store_true")
        if name == "encode-once":
            s.add_argument("--frames", type=int, default=10)
            s.add_argument("--reps", type=int, default=5)
        if name == "quality":
            s.add_argument("--sequences", type=int, default=10)
            s.add_argument("--frames-min", type=int, default=10)
            s.add_argument("--frames-max", type=int, default=30)
            s.add_argument("--modes", default="video,sparse")
            s.add_argument("--seed", type=int, default=4242)
            s.add_argument("--input-size", default=None, help="network input WxH (default: the weights' training "
                           "size, as reconstruct uses; before session 9 the network ran at --size)")
            s.add_argument("--align", default=DEFAULT_ALIGNMENT, help="trajectory alignment(s) of the scene depth, "
                           f"comma separated ({', '.join(ALIGNMENTS)}); the first one fills the main table")
            s.add_argument("--style", choices=("procedural", "catalogue"), default="procedural",
                           help="synthetic rooms (catalogue: needs the Sweet Home 3D catalogue, `make assets`)")
            s.add_argument("--variants", default="paper (chain),+ refine,accurate",
                           help=f"comma-separated, of: {', '.join(VARIANTS)}")
            for flag in ("pose-noise-m", "pose-noise-deg", "plane-noise-m", "plane-noise-deg", "wrong-matches"):
                s.add_argument(f"--{flag}", type=float, default=0.0, help="oracle noise (with --weights oracle)")
    args = p.parse_args(argv)
    if args.cmd == "quality" and not args.weights:
        p.error("quality needs --weights NAME_OR_PATH (or --weights oracle for the ground-truth reference)")
    {"scaling": scaling, "_run": _run_one, "encode-once": encode_once, "quality": quality}[args.cmd](args)


if __name__ == "__main__":
    main()
