"""One library call per job: what each `seqplanes` command does, for Python users (the CLI only parses flags and
calls these).

    import seqplanes
    scene = seqplanes.reconstruct_folder("examples/room", seqplanes.ScenePaths.beside("out/scene.glb", rrd=True))
    print(scene.report.pose_sources, len(scene.tracks))

* :func:`reconstruct_folder` -- ``seqplanes reconstruct``: read a folder, reconstruct it, compare with ground truth
  and COLMAP when asked (:func:`report`), write every output in one transaction (``io.export.write_all``).
* :func:`fuse_predictions` -- ``seqplanes fuse``: fusion again from saved predictions, without the network.
* :func:`load_predictor` -- the network with shipped or given weights (or the ground-truth oracle of a synthetic
  sequence), at the input size recorded in the weights.
* :func:`evaluate_pairs` -- ``seqplanes evaluate`` (pair benchmark) on any pairs, e.g. :func:`synthetic_pairs`
  (a held-out synthetic split), :func:`public_pairs` (ScanNetv2, Matterport3D: each at its own threshold theta,
  ``eval.options.THETA_BY_DATASET``) or ``eval.benchmark.FolderPairs``; returns the summary ``--json`` writes.
* :func:`evaluate_frames` -- ``seqplanes evaluate --dataset scannetv1``: PlaneRecTR's single-view protocol.
* :func:`evaluate_scene` -- ``seqplanes evaluate --data SEQ --scene``: reconstruct a sequence folder with depth and
  poses and score scene depth, single-view planar depth and poses.
* Training: ``seqplanes.train.loop.run(out, data=DataSpec(...), config=TrainConfig.for_phase(...))`` is the call
  ``seqplanes train`` makes.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time

from seqplanes.errors import InputError
from seqplanes.eval.options import DEFAULT_ALIGNMENT, DEFAULT_THETA, theta_for
from seqplanes.features import calibration
from seqplanes.io.atomic import remove_created_dirs_on_error
from seqplanes.io.export import ScenePaths, write_all
from seqplanes.io.frames import read_frames
from seqplanes.io.paths import check_outputs
from seqplanes.pipeline import ReconstructOptions, fuse, predict, texture
from seqplanes.progress import Progress, no_progress
from seqplanes.types import Frames, Scene

# COLMAP's mapper runs this many times (seeds 0, 1, 2) in a COLMAP check: one run now and then breaks (the first 60
# HoloLens frames: 0.024 m with seed 0, 0.87 and 0.20 m with seeds 1 and 2), and three show which run the others
# back and whether COLMAP is a reference at all on the frames (docs/architecture.md, "COLMAP's mapper on our matches")
COLMAP_RUNS = 3


def load_predictor(weights: str | os.PathLike | None = None, *, input_size: tuple[int, int] | None = None,
                   oracle_frames: Frames | None = None, theta: float | None = None, device: str | None = None):
    """``(predictor, name)``: the network with ``weights`` (a shipped name or a .safetensors file; default the
    shipped default) at ``input_size`` (default: the size the weights were trained at), or, with
    ``oracle_frames``, the ground truth of that synthetic sequence (testing and diagnostics)."""
    if oracle_frames is not None:
        from seqplanes.predictors.oracle import OraclePredictor

        try:
            return OraclePredictor.from_frames(oracle_frames), "oracle"
        except InputError as e:  # `oracle`: the CLI shows its flag (cli.LIBRARY_FLAGS)
            raise InputError(f"`oracle` needs a synthetic sequence: {e}; or drop `oracle`") from None
    from seqplanes.model import weights as w
    from seqplanes.predictors.network import NetworkPredictor

    name = weights or w.DEFAULT_WEIGHTS
    network = w.load(name)
    size = tuple(input_size) if input_size else w.trained_input_size(name)
    kwargs = {k: v for k, v in (("theta", theta), ("device", device)) if v is not None}
    return NetworkPredictor(network, input_size=size, **kwargs), str(name)


def report(scene: Scene, frames: Frames | None = None, *, colmap: bool = False,
           colmap_model: str | os.PathLike | None = None, progress: Progress | None = None,
           colmap_runs: int = COLMAP_RUNS) -> Scene:
    """``scene`` with its pose errors against its ground truth (when the input had it) and, with ``colmap``
    (run COLMAP's incremental SfM on the frames) or ``colmap_model`` (an existing model), COLMAP's registration and
    its trajectory against ours and the ground truth, in ``scene.report`` (``pose_errors``, ``colmap``) and the time
    taken in ``scene.timings["colmap"]``. COLMAP's mapper runs ``colmap_runs`` times (seeds 0, 1, ...) on the same
    features and matches and the run of the most frames and the lowest reprojection error is reported, with whether
    they agree (``eval.trajectory.colmap_report``). A COLMAP failure is reported in ``report.colmap["error"]``, not
    raised."""
    from seqplanes.eval.trajectory import compare_trajectories

    changes, timings = {}, dict(scene.timings)
    if scene.gt_world_from_cam is not None:
        changes["pose_errors"] = compare_trajectories(scene.world_from_cam, scene.gt_world_from_cam)
    if colmap or colmap_model:
        if frames is None:
            raise ValueError("report: comparing with COLMAP needs the frames")
        t = time.perf_counter()
        changes["colmap"] = _colmap_comparison(scene, frames, colmap_model, progress, colmap_runs)
        timings["colmap"] = time.perf_counter() - t
    return dataclasses.replace(scene, report=scene.report.replace(**changes), timings=timings)


def _colmap_comparison(scene: Scene, frames: Frames, model_dir, progress, runs: int = 1) -> dict:
    from seqplanes.eval.trajectory import colmap_report
    from seqplanes.io import colmap as colmap_io

    if model_dir:
        sfm = colmap_io.read_sequence_model(model_dir, frames.names)
    else:
        with tempfile.TemporaryDirectory(prefix="seqplanes-colmap-") as work:
            try:
                sfm = colmap_io.run_sequence_sfm(frames, work, num_threads=max(1, os.cpu_count() or 1),
                                                 more_seeds=range(1, max(1, int(runs))), progress=progress)
            except (RuntimeError, ValueError) as e:  # COLMAP gives up on some inputs: report, do not fail the run
                return {"error": str(e)}
    return colmap_report(scene, sfm)


def intrinsics_report(K, source: str, estimate: calibration.FocalEstimate | None = None,
                      bundle: dict | None = None) -> dict:
    """scene.json's ``info.intrinsics``: where K came from and the values used (after the bundle adjustment where it
    refined the focal length: ``refined_from_px``, the value before), with the estimate's details when the focal
    length was estimated from the frames."""
    out = {"source": source, "fx": float(K[0][0]), "fy": float(K[1][1]), "cx": float(K[0][2]), "cy": float(K[1][2])}
    if bundle and bundle.get("focal_px_before") is not None:
        out["refined_from_px"] = float(bundle["focal_px_before"])
    return out | ({"estimate": estimate.as_dict()} if estimate is not None else {})


def _frame_planes_for(options: ReconstructOptions, paths: ScenePaths, spawn_viewer: bool) -> ReconstructOptions:
    """``options`` keeping every frame's per-pixel planes (``keep_frame_planes``) only where an output uses them (the
    recording draws them, the predictions file saves them): kept for nothing, they grew memory by ~8 bytes per
    network pixel and frame, so a long input ran out of memory (issue 28)."""
    used = paths.rrd is not None or paths.predictions is not None or spawn_viewer
    return options if used or not options.keep_frame_planes else dataclasses.replace(options, keep_frame_planes=False)


def reconstruct_folder(
    input: str | os.PathLike,
    output: str | os.PathLike | ScenePaths,
    *,
    options: ReconstructOptions | None = None,
    weights: str | os.PathLike | None = None,
    input_size: tuple[int, int] | None = None,
    oracle: bool = False,
    intrinsics: str | os.PathLike | None = None,
    fov_deg: float | None = None,
    stride: int | None = None,
    max_frames: int | None = None,
    fps: float | None = None,
    gt_poses_tum: str | os.PathLike | None = None,
    colmap: bool = False,
    colmap_model: str | os.PathLike | None = None,
    colmap_runs: int = COLMAP_RUNS,
    spawn_viewer: bool = False,
    progress: Progress | None = None,
) -> Scene:
    """Reconstruct the frames in ``input`` (a sequence folder, a folder of images or a video file: K from
    ``intrinsics`` (a K.txt), ``fov_deg``, the images' EXIF focal length, else estimated from the frames,
    ``calibration.with_intrinsics``) and write the scene to ``output`` (a .glb path, scene.json beside it, or
    :class:`ScenePaths` for a recording and a preview too). ``options`` default to
    :class:`~seqplanes.pipeline.ReconstructOptions` (every pair's pose verified by keypoints); with ``oracle`` the
    ground truth of a synthetic sequence predicts (its poses are exact, so the default options take the network's,
    i.e. the oracle's, poses). ``colmap`` / ``colmap_model``: compare with COLMAP (:func:`report`; its
    mapper run ``colmap_runs`` times). The planes are
    textured from the frames before anything is written (``options.texture``, :func:`~seqplanes.pipeline.texture`).
    A video's frames are chosen by content unless ``stride`` (every S-th decoded frame) or ``fps`` is given
    (``io.video.read_video``); ``max_frames`` caps them in every case. Returns the scene as written.

    Bad input raises ``InputError`` before anything is written; outputs are written all together or not at all,
    and a folder this call created is removed again when it fails. Memory: the scene's ``frame_planes`` are kept
    only when the recording or the predictions file uses them (else the returned scene has none)."""
    paths = output if isinstance(output, ScenePaths) else ScenePaths.beside(output)
    inputs = {"input": input} | {k: v for k, v in (("intrinsics", intrinsics), ("ground-truth poses", gt_poses_tum),
                                                 ("COLMAP model", colmap_model)) if v is not None}
    check_outputs(paths.files(), inputs)
    t_start = time.perf_counter()
    with remove_created_dirs_on_error():
        frames = read_frames(input, intrinsics=intrinsics, fov_deg=fov_deg, stride=stride, max_frames=max_frames,
                             fps=fps, gt_poses_tum=gt_poses_tum, intrinsics_required=False, progress=progress)
        if stride is None and frames.video is None:
            stride = 1  # what a folder's run has always recorded
        try:
            return _reconstruct_frames(frames, paths, options=options, weights=weights, input_size=input_size,
                                       oracle=oracle, colmap=colmap, colmap_model=colmap_model,
                                       colmap_runs=colmap_runs, spawn_viewer=spawn_viewer, progress=progress,
                                       run={"input": str(input), "stride": stride, "max_frames": max_frames},
                                       t_start=t_start)
        finally:
            close = getattr(frames.images, "close", None)  # a video's cached frames (io.video.VideoFrameSource)
            if close is not None:
                close()


def _reconstruct_frames(frames: Frames, paths: ScenePaths, *, options, weights, input_size, oracle, colmap,
                        colmap_model, colmap_runs, spawn_viewer, progress, run: dict, t_start: float) -> Scene:
    """The part of :func:`reconstruct_folder` after the frames are read: K where none was given, predict, fuse,
    compare, texture, write."""
    t_read = time.perf_counter() - t_start
    frames, estimate = calibration.with_intrinsics(frames, progress=progress)  # no K given nor in EXIF
    t_calibration = time.perf_counter() - t_start - t_read
    if oracle:
        predictor, name = load_predictor(oracle_frames=frames)
        if options is None:
            from seqplanes.features.verify import VerifyOptions

            options = ReconstructOptions(verify=VerifyOptions(poses="network"))
    else:
        predictor, name = load_predictor(weights, input_size=input_size)
    paths.prepare()  # creates missing output folders: only now that the input is good
    options = _frame_planes_for(options or ReconstructOptions(), paths, spawn_viewer)
    predictions = predict(frames, predictor, options, progress)
    scene = fuse(predictions, options, progress, frames=frames)  # the frames again: the multi-view planes
    made = scene.report.replace(predictor_name=name, video=frames.video.as_dict() if frames.video else None,
                                intrinsics=intrinsics_report(scene.K, frames.intrinsics_source, estimate,
                                                             scene.report.bundle), **run)
    timings = {"reading": t_read} | ({"calibration": t_calibration} if estimate is not None else {})
    scene = dataclasses.replace(scene, timings=dict(scene.timings) | timings, report=made,
                                frame_sources=frames.sources)
    scene = report(scene, frames, colmap=colmap, colmap_model=colmap_model, progress=progress,
                   colmap_runs=colmap_runs)
    scene = texture(scene, frames, options.texture, progress)
    return write_all(scene, frames, paths, predictions=predictions if paths.predictions else None,
                     spawn_viewer=spawn_viewer, progress=progress)


def fuse_predictions(
    predictions: str | os.PathLike,
    output: str | os.PathLike | ScenePaths,
    *,
    options: ReconstructOptions | None = None,
    progress: Progress | None = None,
) -> Scene:
    """Fuse the predictions that ``reconstruct_folder(..., ScenePaths(predictions=FILE))`` (``reconstruct
    --save-predictions``) saved into a scene again, with other fusion ``options`` and without the network, and
    write it to ``output`` as :func:`reconstruct_folder` does (no recording images: the predictions keep none).
    The pairs and their verification are the saved ones; only the fusion fields of ``options`` apply."""
    from seqplanes.io.predictions import read_predictions

    paths = output if isinstance(output, ScenePaths) else ScenePaths.beside(output)
    check_outputs(paths.files(), {"predictions file": predictions})
    with remove_created_dirs_on_error():
        saved = read_predictions(predictions)
        paths.prepare()
        scene = fuse(saved, options or ReconstructOptions(), progress)
        run = scene.report.replace(predictions_file=str(predictions),
                                   intrinsics=intrinsics_report(scene.K, scene.report.intrinsics_source))
        scene = report(dataclasses.replace(scene, report=run))
        return write_all(scene, None, paths, progress=progress)


def synthetic_pairs(seed: int = 1000, num_pairs: int = 300, size: tuple[int, int] = (128, 96), mode: str = "sparse",
                    *, style: str = "procedural", assets: str | os.PathLike | None = None):
    """The held-out synthetic split of ``seqplanes evaluate``: pairs ``0 .. num_pairs-1`` of synthetic seed ``seed``
    (use a seed never used in training) rendered at ``size``; ``style`` catalogue needs the Sweet Home 3D catalogue
    (``make assets``, or ``assets``)."""
    from seqplanes.eval import benchmark

    try:
        return benchmark.SynthPairs(seed, num_pairs, tuple(size), mode, style=style, assets=assets)
    except FileNotFoundError as e:
        raise InputError(f"{e}; run `make assets` or give `assets`") from None


def public_pairs(dataset: str, root: str | os.PathLike | None, split: str = "test", max_pairs: int | None = None):
    """The evaluation pairs of a public two-view split (``scannetv2``, ``mp3d``; docs/datasets.md) under ``root``, at
    their own resolution (``eval.benchmark.PublicPairs``; :func:`evaluate_pairs` scores them at the split's theta)."""
    from seqplanes.datasets import build_dataset, sample_kind
    from seqplanes.eval.benchmark import PublicPairs

    _check_root(dataset, root)
    if sample_kind(dataset) != "pair":
        raise InputError(f"`dataset` {dataset} is single-view: score its frames with evaluate_frames")
    return PublicPairs(build_dataset(dataset, root, split), dataset, max_pairs)


def _check_root(dataset: str, root) -> None:
    if not root:
        raise InputError(f"`dataset` {dataset} needs `root`, the folder of its files (docs/datasets.md)")


def _evaluation_predictor(oracle: bool, *, pairs=None, frames=None, weights=None, input_size=None, theta=None,
                          device=None):
    """``(predictor, name)`` of the benchmarks: the ground truth of ``pairs`` or ``frames`` with ``oracle`` (a check of
    the benchmark), else the network (:func:`load_predictor`)."""
    if oracle:
        from seqplanes.predictors.ground_truth import GroundTruthPredictor

        return GroundTruthPredictor(pairs, frames=frames), "oracle (ground truth)"
    return load_predictor(weights, input_size=input_size, theta=theta, device=device)


def evaluate_frames(
    dataset: str,
    root: str | os.PathLike | None,
    split: str = "test",
    *,
    max_frames: int | None = None,
    weights: str | os.PathLike | None = None,
    input_size: tuple[int, int] | None = None,
    theta: float | None = None,
    oracle: bool = False,
    device: str | None = None,
    config: dict | None = None,
    progress: Progress | None = None,
) -> dict:
    """PlaneRecTR's single-view protocol (segmentation VI / RI / SC, depth and normal recall, plane parameter
    errors) over the first ``max_frames`` (default all) frames of the public single-view split ``dataset``
    (``scannetv1``) under ``root``, at their own resolution; the network (``weights`` at ``input_size``, default the
    size they were trained at; ``theta`` default the split's, ``eval.options.theta_for``) or with ``oracle`` the
    ground truth. Returns the summary ``evaluate --json`` writes (``config`` added to what it records)."""
    from seqplanes.datasets import build_dataset, sample_kind
    from seqplanes.eval import benchmark

    _check_root(dataset, root)
    if sample_kind(dataset) != "frame":
        raise InputError(f"`dataset` {dataset} is a pair split: score it with evaluate_pairs(public_pairs(...))")
    frames = benchmark.DatasetFrames(build_dataset(dataset, root, split), max_frames)
    theta = theta_for(dataset) if theta is None else theta
    predictor, name = _evaluation_predictor(oracle, frames=frames, weights=weights, input_size=input_size,
                                            theta=theta, device=device)
    acc = benchmark.evaluate_frames(predictor, frames, progress=progress or no_progress)
    return acc.summary(config={"predictor": str(name)} | (config or {}) | {
        "dataset": dataset, "root": str(root), "split": split, "protocol": "single-view"})


def evaluate_pairs(
    pairs,
    *,
    weights: str | os.PathLike | None = None,
    input_size: tuple[int, int] | None = None,
    theta: float | None = None,
    oracle: bool = False,
    poses: str = "network",
    colmap: bool = False,
    colmap_features: int = 4096,
    colmap_threads: int = 1,
    device: str | None = None,
    config: dict | None = None,
    progress: Progress | None = None,
) -> dict:
    """Score the network (``weights``, fed at ``input_size``: default the size they were trained at) on ``pairs``
    (a sequence of ``eval.benchmark.EvalPair``) with the paper's metrics, and COLMAP's two-view peer beside it
    (``colmap``); ``theta``: the correspondence threshold, by default the split's for :func:`public_pairs`
    (Matterport3D 0.08), else 0.17 (``eval.options.theta_for``); ``poses`` network (the paper's protocol), keypoints
    or auto (verified as ``reconstruct`` does); ``oracle`` scores the ground truth itself (a check of the benchmark).
    Returns the summary (``config`` added to what it records)."""
    from seqplanes.eval import benchmark
    from seqplanes.features.verify import VerifyOptions

    theta = theta_for(getattr(pairs, "dataset_name", None)) if theta is None else theta
    predictor, name = _evaluation_predictor(oracle, pairs=pairs, weights=weights, input_size=input_size, theta=theta,
                                            device=device)
    estimator = None
    if colmap:
        from seqplanes.features.two_view import TwoViewEstimator

        estimator = TwoViewEstimator(max_features=colmap_features, num_threads=colmap_threads)
    acc = benchmark.evaluate_pairs(predictor, pairs, colmap=estimator, progress=progress or no_progress,
                                   verify=VerifyOptions(poses=poses))
    input_size = getattr(predictor, "input_size", None)
    return acc.summary(config={"predictor": str(name), "theta": theta, "colmap": colmap, "poses": poses,
                               "input_size": list(input_size) if input_size else None} | (config or {}))


def evaluate_scene(
    data: str | os.PathLike,
    *,
    weights: str | os.PathLike | None = None,
    input_size: tuple[int, int] | None = None,
    theta: float | None = None,
    oracle: bool = False,
    options: ReconstructOptions | None = None,
    stride: int | None = None,
    max_frames: int | None = None,
    video: str | os.PathLike | None = None,
    fps: float | None = None,
    align: str = DEFAULT_ALIGNMENT,
    device: str | None = None,
    config: dict | None = None,
    progress: Progress | None = None,
) -> dict:
    """The scene protocol on the sequence folder ``data`` (``depth/`` and poses for every frame): reconstruct every
    ``stride``-th frame (``options``; default: as ``reconstruct`` does, and the network's poses with ``oracle``),
    then score the fused scene's depth in every view of the span (used and novel), each frame's planar depth and
    the poses (``eval.sequence``). With ``video`` (the folder's frames as a video), the frames are those
    ``reconstruct`` chooses from the video (by content, or ``stride`` / ``fps``), matched to the folder's ground
    truth by ``video_frame``. Returns the summary ``evaluate --scene --json`` writes."""
    from seqplanes.eval import sequence

    if video is not None:
        seq = sequence.read_video_views(data, video, stride=stride, fps=fps, max_frames=max_frames, progress=progress)
    elif fps is not None:
        raise InputError("`fps` chooses frames of a video: give `video` too")
    else:
        seq = sequence.read_sequence_views(data, stride=1 if stride is None else stride, max_frames=max_frames,
                                           progress=progress)
    try:
        return _evaluate_views(seq, data, weights=weights, input_size=input_size, theta=theta, oracle=oracle,
                               options=options, max_frames=max_frames, align=align, device=device,
                               config=(config or {}) | ({"video": str(video)} if video is not None else {}),
                               progress=progress)
    finally:
        close = getattr(seq.used.images, "close", None)  # a video's cached frames
        if close is not None:
            close()


def _evaluate_views(seq, data, *, weights, input_size, theta, oracle, options, max_frames, align, device, config,
                    progress) -> dict:
    from seqplanes.eval import sequence
    from seqplanes.features.verify import VerifyOptions

    theta = DEFAULT_THETA if theta is None else theta
    if oracle:
        predictor, name = load_predictor(oracle_frames=seq.used)
        name = "oracle (ground truth)"
        options = options or ReconstructOptions(verify=VerifyOptions(poses="network"))
    else:
        predictor, name = load_predictor(weights, input_size=input_size, theta=theta, device=device)
    options = options or ReconstructOptions()
    result = sequence.evaluate_sequence(seq, predictor, options, alignment=align, progress=progress)
    return result.as_dict(config={
        "predictor": str(name), "data": str(data), "stride": seq.stride, "max_frames": max_frames,
        "input_size": list(getattr(predictor, "input_size", ())) or None, "theta": theta,
        "refine": options.refine.enabled, "poses": options.verify.poses,
        "align": align} | (config or {}))


__all__ = ["ScenePaths", "evaluate_frames", "evaluate_pairs", "evaluate_scene", "fuse_predictions", "load_predictor",
           "public_pairs", "reconstruct_folder", "report", "synthetic_pairs", "write_all"]
