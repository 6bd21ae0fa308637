"""Multi-view planes against the network's planes, end to end: scene delta1 (used / novel views), tracks and time.

The network and keypoint stage runs once per sequence (``pipeline.predict``); each variant is one ``pipeline.fuse``
of the same predictions with the frames, then the scene-depth protocol of ``evaluate --scene``
(``eval.scene_depth``). Variants are named option sets (``VARIANTS``), so a comparison is always matched: same
predictions, same poses up to the variant's own stages, same views.

    python benchmarks/bench_multiview.py --data examples/room ../shared/data/real/hololens_office_a:2 \
        --variants network,multiview --json docs/eval/multiview.json [--perturb 6]

One run's scene delta1 on a real sequence moves by up to 0.04 under a change that should not matter (session 19,
docs/architecture.md "How far one run's figure moves"). ``--perturb K`` also fuses each variant K more times with
the multi-view search's patch centres changed slightly (``PERTURBED_SAMPLES``) and reports the mean and the standard
deviation over those runs beside the single run: compare variants by those means.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from seqplanes import geometry as g
from seqplanes import jobs
from seqplanes.eval.metrics import depth_scores
from seqplanes.eval.scene_depth import align_scene, render_depth, scene_depth
from seqplanes.eval.sequence import read_sequence_views
from seqplanes.eval.trajectory import compare_trajectories
from seqplanes.fusion.bundle import BundleOptions
from seqplanes.fusion.extents import ExtentOptions
from seqplanes.fusion.merge import MergeOptions
from seqplanes.fusion.multiview import MultiviewOptions
from seqplanes.fusion.visibility import VisibilityOptions
from seqplanes.io.predictions import read_predictions, write_predictions
from seqplanes.io.preview import TrackCaster
from seqplanes.pipeline import ReconstructOptions, fuse, predict

BASE = ReconstructOptions()
PERTURBED_SAMPLES = (60, 68, 62, 66, 63, 65)  # patch centres of the perturbed runs (64 by default), in this order
VARIANTS = {
    "network": dataclasses.replace(BASE, multiview=MultiviewOptions(enabled=False)),
    "multiview": BASE,
    **{f"search-fallback{k}": dataclasses.replace(BASE, multiview=MultiviewOptions(search_fallback=bool(k)))
       for k in (0, 1)},
    "no-rotation-tracks": dataclasses.replace(BASE, bundle=BundleOptions(rotation_tracks=False)),
    "scale-from-depth": dataclasses.replace(BASE, bundle=BundleOptions(scale_from="depth")),
    "rotation-run-6": dataclasses.replace(BASE, bundle=BundleOptions(rotation_run=6)),
    # the bundle adjustment's start rotations averaged (BundleOptions.average_rotations)
    **{f"average-rotations-{m}": dataclasses.replace(BASE, bundle=BundleOptions(average_rotations=m))
       for m in ("never", "slow", "always")},
    # a later start of a slow stretch's solve kept when its median error is below this times the one kept so far
    **{f"restart-margin-{m}": dataclasses.replace(BASE, bundle=BundleOptions(restart_margin=m)) for m in (0.95, 1.0)},
    "offsets-16": dataclasses.replace(BASE, multiview=MultiviewOptions(offsets=(1, 2, 3, 4, 6, 8, 12, 16))),
    **{f"min-area-{a}": dataclasses.replace(BASE, extent=ExtentOptions(min_area_m2=a))
       for a in (0, 0.05, 0.1, 0.15, 0.2)},
    **{f"min-area-unscored-{a}": dataclasses.replace(BASE, extent=ExtentOptions(min_area_unscored_m2=a))
       for a in (0, 0.02, 0.05)},
    # a searched plane taken when it beats the proposal by this much mean ZNCC (0 by default, 0.03 before session 29)
    **{f"min-gain-{m}": dataclasses.replace(BASE, multiview=MultiviewOptions(min_gain=m))
       for m in (0.0, 0.01, 0.02, 0.03)},
    # the mean ZNCC a searched plane must reach to be taken (0.35 by default)
    **{f"min-score-{m}": dataclasses.replace(BASE, multiview=MultiviewOptions(min_score=m)) for m in (0.25, 0.45)},
    # textured patch centres a segment needs to be searched (30 by default) and the texture floor (0.02 by default)
    "min-textured-20": dataclasses.replace(BASE, multiview=MultiviewOptions(min_textured=20)),
    "min-std-0.015": dataclasses.replace(BASE, multiview=MultiviewOptions(min_std=0.015)),
    # outlines clipped deeper than this times the camera's distance to the plane (ExtentOptions.max_depth_ratio)
    **{f"depth-ratio-{r:g}": dataclasses.replace(BASE, extent=ExtentOptions(max_depth_ratio=r))
       for r in (0.0, 3.0, 4.0, 6.0)},
    # single-frame tracks of an unjudged frame between judged ones kept (VisibilityOptions.single_frame_between_scored)
    "single-frame-between-kept": dataclasses.replace(BASE, visibility=dataclasses.replace(
        BASE.visibility, single_frame_between_scored=False)),
    "multiview-no-relabel": dataclasses.replace(BASE, multiview=MultiviewOptions(relabel=False)),
    "multiview-network-matches": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False)),
    "multiview-share-only": dataclasses.replace(BASE, multiview=MultiviewOptions(match_deg=180.0, match_offset=100.0)),
    "multiview-loose": dataclasses.replace(BASE, multiview=MultiviewOptions(match_deg=20.0, match_offset=0.25)),
    "mv-drop0.2": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False, drop_below=0.2)),
    "mv-drop0.35": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False, drop_below=0.35)),
    "mv-none0.6": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False, none_cost=0.6)),
    "mv-none0.9": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False, none_cost=0.9)),
    "mv-drop-all-failed": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False, drop_below=1.0)),
    "mv-no-reassociate": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False),
                                             merge=MergeOptions(reassociate=False)),
    "mv-tight-merge": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False),
                                          merge=MergeOptions(max_angle_deg=8.0, max_offset_m=0.08)),
    "mv-loose-merge": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False, none_cost=0.6),
                                          merge=MergeOptions(max_angle_deg=25.0, max_offset_m=0.4,
                                                             reassociate_max_angle_deg=15.0,
                                                             reassociate_max_offset_m=0.25)),
    "mv-fast": dataclasses.replace(BASE, multiview=MultiviewOptions(rematch=False, none_cost=0.6, width=256,
                                                                    samples=48)),
    "mv-no-visibility": dataclasses.replace(BASE, visibility=VisibilityOptions(enabled=False)),
    "mv-visibility-0.25": dataclasses.replace(BASE, visibility=VisibilityOptions(max_share=0.25)),
    "mv-visibility-0.6": dataclasses.replace(BASE, visibility=VisibilityOptions(max_share=0.6)),
    "mv-drop0.2-none0.6": dataclasses.replace(BASE, multiview=MultiviewOptions(drop_below=0.2, none_cost=0.6)),
    "mv-drop0.2-none0.8": dataclasses.replace(BASE, multiview=MultiviewOptions(drop_below=0.2)),
    "mv-search4-nomax": dataclasses.replace(BASE, multiview=MultiviewOptions(search_views=4, max_baseline=1e9)),
    "mv-A": dataclasses.replace(BASE, multiview=MultiviewOptions(drop_below=0.2, none_cost=0.6, max_baseline=1e9)),
    "mv-A-max": dataclasses.replace(BASE, multiview=MultiviewOptions(drop_below=0.2, none_cost=0.6)),
    "mv-vis-all-frames": dataclasses.replace(BASE, visibility=VisibilityOptions(scored_only=False)),
    "mv-no-alt": dataclasses.replace(BASE, multiview=MultiviewOptions(alt_steps=0)),
    "mv-merge12": dataclasses.replace(BASE, merge=MergeOptions(max_angle_deg=12.0, max_offset_m=0.15)),
    "mv-merge8": dataclasses.replace(BASE, merge=MergeOptions(max_angle_deg=8.0, max_offset_m=0.08)),
    "mv-2views": dataclasses.replace(BASE, multiview=MultiviewOptions(min_views=2)),
    "mv-reach0.15": dataclasses.replace(BASE, multiview=MultiviewOptions(reach=0.15)),
    "vis-share0.3": dataclasses.replace(BASE, visibility=VisibilityOptions(max_share=0.3)),
    "vis-share0.6": dataclasses.replace(BASE, visibility=VisibilityOptions(max_share=0.6)),
    "vis-share1.0": dataclasses.replace(BASE, visibility=VisibilityOptions(max_share=1.0)),
    "no-carve": dataclasses.replace(BASE, visibility=VisibilityOptions(carve=False)),  # before session 17
    "carve-cell0.1": dataclasses.replace(BASE, visibility=VisibilityOptions(carve=True, carve_cell_m=0.1)),
    "carve-views3": dataclasses.replace(BASE, visibility=VisibilityOptions(carve=True, carve_min_views=3)),
    "carve-views1": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_min_views=1)),
    "carve-ratio1.15": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_ratio=1.15)),
    "carve-ratio1.1": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_ratio=1.1)),
    "carve-ratio1.05": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_ratio=1.05)),
    "carve-drop0.5": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_drop_share=0.5)),
    "carve-drop0.3": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_drop_share=0.3)),
    "carve-drop0.7": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_drop_share=0.7)),
    "carve-drop0.9": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_drop_share=0.9)),
    "carve-window16": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_window=16)),
    "carve-window30": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_window=30)),
    # every frame joined by trusted links judges (the default since session 20); 8 frames before
    "carve-window8": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_window=8)),
    "carve-cell0.03": dataclasses.replace(BASE, visibility=VisibilityOptions(carve_cell_m=0.03)),
    "vis-share0.2": dataclasses.replace(BASE, visibility=VisibilityOptions(max_share=0.2)),
    "vis-window16": dataclasses.replace(BASE, visibility=VisibilityOptions(window=16)),
    "vis-ratio1.15": dataclasses.replace(BASE, visibility=VisibilityOptions(ratio=1.15)),
    "mv-reach0.2": dataclasses.replace(BASE, multiview=MultiviewOptions(reach=0.2)),
    "mv-reach0.25": dataclasses.replace(BASE, multiview=MultiviewOptions(reach=0.25)),
    # session 19, speed: fewer patch centres per plane, a coarser working resolution
    **{f"mv-samples-{n}": dataclasses.replace(BASE, multiview=MultiviewOptions(samples=n)) for n in (32, 48)},
    "mv-width-256": dataclasses.replace(BASE, multiview=MultiviewOptions(width=256)),
    # session 19: an alternative normal that wins the offset sweep, against the own normal refined to the end too
    "alt-greedy": dataclasses.replace(BASE, multiview=MultiviewOptions(alt_choice="greedy")),
    "alt-margin": dataclasses.replace(BASE, multiview=MultiviewOptions(alt_choice="margin")),
    "alt-max": dataclasses.replace(BASE, multiview=MultiviewOptions(alt_choice="max")),
    "alt-max-samples-48": dataclasses.replace(BASE, multiview=MultiviewOptions(alt_choice="max", samples=48)),
    "alt-max-margin-0": dataclasses.replace(BASE, multiview=MultiviewOptions(alt_margin=0.0)),
    "alt-max-margin-0.02": dataclasses.replace(BASE, multiview=MultiviewOptions(alt_margin=0.02)),
    # session 21, speed: other planes' normals within 5 / 15 deg of one already taken are one hypothesis
    **{f"alt-unique{a}": dataclasses.replace(BASE, multiview=MultiviewOptions(alt_unique_deg=float(a)))
       for a in (0, 5, 15)},
    # session 21, speed: the tilt rounds of 4 deg and finer try the tilts about each axis alone
    "tilt-cross5": dataclasses.replace(BASE, multiview=MultiviewOptions(cross_below_deg=5.0)),
    # session 21, the track count: two planes of one frame within a wider angle / offset share are one
    **{f"mv-merge{a}": dataclasses.replace(BASE, multiview=MultiviewOptions(merge_deg=float(a), merge_offset=a / 100))
       for a in (6, 10)},
    # session 22: a frame with fewer than two source views within 15% takes them within 20 / 25% (0: never, before)
    **{f"wide-baseline{a}": dataclasses.replace(BASE, multiview=MultiviewOptions(wide_baseline=a / 100))
       for a in (0, 20, 25)},
    # session 22: the finished tracks of one surface joined (planes within a deg and a cm, extents within 10 / 15 cm)
    **{f"join-coplanar{a}": dataclasses.replace(BASE, merge=MergeOptions(
        join_max_angle_deg=float(a), join_max_offset_m=a / 100, join_max_gap_m=0.1 if a < 10 else 0.15))
       for a in (0, 8, 10, 12)},
    # the whole-track free-space drop also needs this many seeing-through frames per observing frame (session 26)
    **{f"through-frames-{r:g}": dataclasses.replace(BASE, visibility=VisibilityOptions(through_frames=r))
       for r in (0.0, 0.5, 1.0)},
    # session 27: the bundle adjustment's gauge held by the first frame and the farthest one, Ceres' cost tolerance
    "bundle-gauge-far": dataclasses.replace(BASE, bundle=BundleOptions(gauge="farthest", function_tolerance=1e-6)),
}


def frame_delta1(scene, seq, scale: float) -> float:
    """Mean over used views of delta1 of each frame's own fused planes (``Scene.frame_summaries``, metres through
    the scene alignment's ``scale``) against its ground-truth depth: what fusion had before tracks and extents."""
    out = []
    for i, summary in zip(seq.used_index, scene.frame_summaries, strict=True):
        gt = np.asarray(seq.views.gt_depth[i], dtype=np.float64)
        h, w = gt.shape
        labels = summary.rasterize((w, h))
        rays = g.pixel_rays(g.scale_intrinsics(scene.K, w / scene.width, h / scene.height), h, w)
        depth = np.zeros((h, w))
        for k in range(summary.num_planes):
            m = labels == k
            depth[m] = scale * summary.offsets[k] / np.maximum(rays[m] @ summary.normals[k], 1e-6)
        valid = gt > 0
        ratio = np.maximum(depth[valid] / gt[valid], gt[valid] / np.maximum(depth[valid], 1e-9))
        out.append(float(np.mean((depth[valid] > 0) & (ratio < 1.25))))
    return float(np.mean(out))


def own_tracks_delta1(scene, seq, alignment) -> float:
    """Mean over used views of scene delta1 with only the tracks that frame observes: the fused planes without
    the other frames' surfaces in front of them (what the union of tracks costs, against :func:`frame_delta1`)."""
    aligned = align_scene(scene, alignment)
    gt_poses = np.asarray(seq.views.gt_world_from_cam, dtype=np.float64)
    out = []
    for j, i in enumerate(seq.used_index):
        own = tuple(t for t in aligned.tracks if any(f == j for f, _ in t.observations) and len(t.faces))
        gt = np.asarray(seq.views.gt_depth[i], dtype=np.float64)
        h, w = gt.shape
        if not own:
            out.append(0.0)
            continue
        caster = TrackCaster(dataclasses.replace(aligned, tracks=own))
        K = g.scale_intrinsics(seq.views.K, w / seq.views.width, h / seq.views.height)
        out.append(depth_scores(render_depth(caster, gt_poses[i], K, w, h), gt).delta1)
    return float(np.mean(out))


def _predictions(seq, weights: str | None, cache: str | None, key: str):
    """The network and keypoint stage of ``seq.used`` (read from / saved to ``cache`` when given)."""
    predictor, name = jobs.load_predictor(weights)
    path = Path(cache) / f"{key}.npz" if cache else None
    if path is not None and path.exists():
        return read_predictions(path), name, float("nan")
    t0 = time.perf_counter()
    predictions = predict(seq.used, predictor, dataclasses.replace(BASE, keep_frame_planes=False))
    elapsed = time.perf_counter() - t0
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_predictions(predictions, path)
    return predictions, name, elapsed


def perturbed(options: ReconstructOptions, samples: int) -> ReconstructOptions:
    """``options`` with the multi-view search on ``samples`` patch centres (a change that should change nothing)."""
    return dataclasses.replace(options, multiview=dataclasses.replace(options.multiview, samples=samples))


def parse_spec(spec: str) -> tuple[str, int, int | None]:
    """``(path, stride, max_frames)`` of ``PATH[:STRIDE[:MAX_FRAMES]]``."""
    parts = spec.split(":")
    return parts[0], int(parts[1]) if len(parts) > 1 and parts[1] else 1, int(parts[2]) if len(parts) > 2 else None


def read_spec(spec: str):
    """``(sequence views, cache key prefix)`` of ``PATH[:STRIDE[:MAX_FRAMES]]``."""
    path, stride, max_frames = parse_spec(spec)
    where = Path(path).resolve()  # the parent's name too: generated folders are all called seq_0000
    key = f"{where.parent.name}_{where.name}_s{stride}" + (f"_m{max_frames}" if max_frames else "")
    return read_sequence_views(path, stride=stride, max_frames=max_frames), key


def run(spec: str, variants: list[str], weights: str | None, cache: str | None = None, diagnose: bool = False,
        perturb: int = 0) -> list[dict]:
    seq, key = read_spec(spec)
    path, stride, max_frames = parse_spec(spec)
    key += f"_{Path(weights).stem if weights else 'shipped'}"
    predictions, name, t_predict = _predictions(seq, weights, cache, key)
    rows = []
    for variant in variants:
        t1 = time.perf_counter()
        scene = fuse(predictions, VARIANTS[variant], frames=seq.used)
        t_fuse = time.perf_counter() - t1
        fit = scene_depth(scene, seq.views, seq.used_index)
        depth = fit.as_dict()
        frames_d1 = frame_delta1(scene, seq, depth["alignment"]["scale"])
        own_d1 = own_tracks_delta1(scene, seq, fit.alignment) if diagnose else None
        gt_poses = np.asarray(seq.views.gt_world_from_cam, dtype=np.float64)[list(seq.used_index)]
        ate = compare_trajectories(scene.world_from_cam, gt_poses)["ate"]
        rows.append({
            "sequence": path, "stride": stride, "max_frames": max_frames, "frames": scene.num_frames,
            "variant": variant, "weights": name, "used_delta1": depth["used"]["delta1"],
            "novel_delta1": (depth.get("novel") or {}).get("delta1"), "frame_planes_delta1": frames_d1,
            "own_tracks_delta1": own_d1, "coverage": depth["used"]["coverage"],
            "abs_rel": depth["used"]["abs_rel"], "ate_m": ate, "tracks": len(scene.tracks), "predict_s": t_predict,
            "fuse_s": t_fuse, "multiview": scene.report.multiview,
        })
        if perturb:
            runs = [scene_depth(fuse(predictions, perturbed(VARIANTS[variant], k), frames=seq.used), seq.views,
                                seq.used_index).as_dict(per_view=False)["used"]["delta1"]
                    for k in PERTURBED_SAMPLES[:perturb]]
            rows[-1] |= {"perturbed_delta1": runs, "perturbed_mean": float(np.mean(runs)),
                         "perturbed_sd": float(np.std(runs, ddof=1)) if len(runs) > 1 else 0.0}
        print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in rows[-1].items()
                          if k not in ("multiview", "sequence", "weights")}), flush=True)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", required=True,
                    help="sequence folders with depth, each as PATH[:STRIDE[:MAX_FRAMES]]")
    ap.add_argument("--variants", default="network,multiview", help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped ones)")
    ap.add_argument("--json", default=None, help="write every row here")
    ap.add_argument("--cache", default=None, help="keep each sequence's predictions here (re-runs skip the network)")
    ap.add_argument("--diagnose", action="store_true", help="also score each view with its own tracks only")
    ap.add_argument("--perturb", type=int, default=0,
                    help=f"also K runs with slightly changed patch centres (K <= {len(PERTURBED_SAMPLES)}): mean, sd")
    args = ap.parse_args(argv)
    rows = [row for spec in args.data
            for row in run(spec, args.variants.split(","), args.weights, args.cache, args.diagnose,
                           min(max(args.perturb, 0), len(PERTURBED_SAMPLES)))]
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
