"""The ``seqplanes`` command: argument parsing, logging, threads and progress bars live here and nowhere else.

Each sub-command is a ``_cmd_<name>(args)`` function; library code is imported lazily so ``--help`` is fast.
Every command runs inside one guard (:func:`main`): a :class:`seqplanes.errors.InputError` becomes a one-line
message and exit code 2; any other exception is a bug: one line saying so and where its traceback was saved, exit
code 1 (``--debug`` shows the traceback instead); Ctrl-C exits 130 and SIGTERM 143, both after the temporaries
of the run are removed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import logging
import math
import os
import re
import signal
import sys
import threading
import weakref
from collections.abc import Iterable
from pathlib import Path

from seqplanes.errors import InputError
from seqplanes.eval.options import ALIGNMENTS, DEFAULT_ALIGNMENT, DEFAULT_THETA, THETA_BY_DATASET
from seqplanes.model.config import PRESETS
from seqplanes.progress import Progress, no_progress
from seqplanes.synth.options import MODES, STYLES

log = logging.getLogger("seqplanes")


# Library messages name a parameter in backticks (`max_frames`, `DatasetFrames.max_frames` where a name alone is
# ambiguous); the CLI shows the flag that sets it (flag_message). A name not listed keeps its backticks.
LIBRARY_FLAGS = {
    # reading frames (reconstruct, evaluate)
    "intrinsics": "--intrinsics", "fov_deg": "--fov", "stride": "--stride", "max_frames": "--max-frames",
    "gt_poses_tum": "--gt-poses-tum", "fps": "--fps", "video": "--video",
    # synth
    "sequences": "--sequences", "frames": "--frames", "mode": "--mode", "size": "--size", "seed": "--seed",
    "style": "--style", "assets": "--assets",
    # evaluate
    "DatasetFrames.max_frames": "--frames", "num_pairs": "--pairs", "SynthPairs.seed": "--synth-seed",
    # train (TrainConfig, LossConfig, DataSpec, run)
    "steps": "--steps", "batch": "--batch", "checkpoint_every": "--checkpoint-every", "log_every": "--log-every",
    "workers": "--workers", "warmup_steps": "--warmup", "lr": "--lr", "backbone_lr_mult": "--backbone-lr-mult",
    "clip_norm": "--clip", "precision": "--precision", "photometric_preset": "--photometric", "w_corr": "--corr-weight",
    "mono_weight_in_pairs": "--mono-weight", "data": "--data", "dataset": "--dataset", "root": "--root",
    "synth_seed": "--synth-seed", "num": "--num", "video_fraction": "--video-fraction", "max_offset": "--max-offset",
    "reuse": "--reuse", "shards": "--shards", "shutter_samples": "--shutter-samples",
    "motion_blur_px": "--motion-blur", "near_views": "--near-views", "shard_size": "--shard-size",
    "phase": "--phase", "out": "--out",
    "resume": "--resume", "max_minutes": "--max-minutes", "init": "--init", "preset": "--model-size",
    "device": "--device", "texture.max_size": "--texture-size",
    # reconstruct, evaluate
    "oracle": "--oracle",
}
_PARAMETER = re.compile(r"`([A-Za-z_][\w.]*)`")


def flag_message(message: str) -> str:
    """A library message as the CLI shows it: each backticked parameter name replaced by its flag."""
    return _PARAMETER.sub(lambda m: LIBRARY_FLAGS.get(m.group(1), m.group(0)), message)


_BARS: weakref.WeakSet = weakref.WeakSet()  # the progress bars progress_factory made (closed ones go with them)


def progress_factory(quiet: bool) -> Progress:
    """The :class:`seqplanes.progress.Progress` library code gets: tqdm, or ``no_progress`` when ``quiet``."""
    if quiet:
        return no_progress

    def progress(iterable: Iterable, desc: str = "", total: int | None = None):
        from tqdm import tqdm

        bar = tqdm(iterable, desc=desc, total=total, leave=False, dynamic_ncols=True, file=sys.stderr)
        _BARS.add(bar)
        return bar

    return progress


def _bars_drawn() -> bool:
    return any(not bar.disable for bar in list(_BARS))


def end_progress_lines() -> None:
    """Close the progress bars still drawn (each clears its line), so the line printed next starts at column 0
    instead of after a bar's text."""
    for bar in list(_BARS):
        bar.close()


class LineSafeHandler(logging.StreamHandler):
    """The log lines of a run on stderr, never written onto a progress bar's line: while bars are drawn each line
    goes through ``tqdm.write`` (bars cleared, the line written, bars drawn again below it). Parameter names in
    backticks become the flags that set them (:func:`flag_message`), as in error lines."""

    def format(self, record: logging.LogRecord) -> str:
        return flag_message(super().format(record))

    def emit(self, record: logging.LogRecord) -> None:
        if not _bars_drawn():
            super().emit(record)
            return
        from tqdm import tqdm

        try:
            tqdm.write(self.format(record), file=self.stream)
            self.flush()
        except Exception:  # noqa: BLE001 - logging's own contract: a failing handler reports, never raises
            self.handleError(record)


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> ``(W, H)``, both positive and within the image limits (docs/formats.md)."""
    from seqplanes import validate

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"size {text!r} is not WxH (e.g. 256x192)") from None
    if w <= 0 or h <= 0:
        raise InputError(f"size {text!r} must have a positive width and height (e.g. 256x192)")
    validate.image_size(w, h, f"size {text!r}")
    return w, h


def colmap_logging(args, needed: bool = True) -> None:
    """COLMAP's own log lines for this run: errors only (the library's default), none with ``--quiet``, all with
    ``--verbose``; pycolmap is imported only when the run uses it (``needed``)."""
    if needed:
        from seqplanes.colmap_runtime import set_colmap_log

        set_colmap_log("all" if args.verbose else "none" if args.quiet else "errors")


def set_threads(n: int | None) -> None:
    """``--threads``: a positive count (torch's own error for 0 or below is a bare RuntimeError)."""
    if n is None:
        return
    from seqplanes import validate

    validate.threads(n, "--threads")
    import torch

    torch.set_num_threads(n)


# string options that never name a path (a folder "train" in the working folder is not the --split train)
_NOT_PATHS = {"command", "size", "input_size", "sizes", "presets", "preset", "model_size", "old_preset", "mode",
              "split", "name", "device", "dataset", "phase"}


def check_io(args, outputs: dict, folder_outputs: tuple[str, ...] = ()) -> dict:
    """Check this run's ``outputs`` ({description: path}) against its inputs and each other before any work
    (:func:`seqplanes.io.paths.check_outputs`). The inputs are every argument that names an existing file or folder
    and is neither one of the command's outputs (its ``outputs`` default) nor in ``_NOT_PATHS``, so a new input
    flag is covered without being listed anywhere."""
    from seqplanes.io.paths import check_outputs

    names = getattr(args, "arg_names", {})
    inputs = {}
    for dest, value in vars(args).items():
        if dest in getattr(args, "outputs", ()) or dest in _NOT_PATHS or not isinstance(value, str) \
                or not os.path.lexists(value):
            continue
        name = names.get(dest, dest)
        name = name if name.startswith("-") else dest  # a positional: "input", "scene"
        inputs[f"{name} {'folder' if os.path.isdir(value) else 'file'}"] = value
    return check_outputs({k: v for k, v in outputs.items() if v is not None}, inputs, folder_outputs=folder_outputs)


# --------------------------------------------------------------------------------------------------
# sub-commands (each owns its parser section and its handler)
# --------------------------------------------------------------------------------------------------


DESCRIPTION = """\
Turn an unposed RGB image sequence of an indoor scene into a planar 3D scene:
a network finds each frame's planes and each pair's relative pose, SIFT
keypoints verify the poses, and fusion joins the frames' planes into one set
of plane meshes with the camera trajectory (scene.glb, and scene.json beside
it; a rerun recording and a preview picture on request).

The main commands: reconstruct (images -> scene), fuse (the scene again from
saved predictions, with other options), evaluate (the paper's metrics on
held-out pairs, public benchmark splits or a sequence with depth), synth
(synthetic sequences with exact ground truth) and train (the network)."""

EPILOG = """\
example:
  seqplanes reconstruct examples/room -o out/scene.glb --rrd out/scene.rrd

Each command has its own options: seqplanes COMMAND --help."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="seqplanes", description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--debug", action="store_true", help="on an error, show the full traceback (an unexpected "
                        "error is re-raised instead of being saved to a file)")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_synth, _add_train, _add_bench, _add_reconstruct, _add_fuse, _add_export_colmap, _add_evaluate):
        add(sub)
    return parser


def _add_synth(sub) -> None:
    p = sub.add_parser(
        "synth", help="generate synthetic planar indoor sequences with exact ground truth",
        description="Write OUT/seq_0000, OUT/seq_0001, ...: rooms (furnished from the Sweet Home 3D catalogue "
        "when one is installed, else procedural) rendered along video or sparse "
        "trajectories, with rgb/, depth/ (16-bit mm), planes/ (16-bit global plane ids), cameras.json, planes.json "
        "and pairs.json (docs/formats.md). The same seed gives byte-identical output.",
    )
    p.add_argument("-o", "--out", required=True, help="new (or empty) output folder")
    p.add_argument("--sequences", type=int, default=1, help="number of sequences (default 1)")
    p.add_argument("--frames", type=int, default=10, help="frames per sequence (default 10)")
    p.add_argument("--mode", default="video", choices=MODES, help="video (adjacent overlap >= 70%%), sparse "
                   "(10-50%%, mean 20-30%%, rotations up to 60 deg) or pan (a slow hand-held pan, about 1 cm and "
                   "0.5 deg per frame); default video")
    p.add_argument("--size", default="640x480", metavar="WxH", help="image size (default 640x480)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--fov", type=float, metavar="DEG", help="horizontal field of view (default: drawn from 55-75)")
    p.add_argument("--style", default="auto", choices=STYLES, help="catalogue (rooms furnished from the Sweet "
                   "Home 3D catalogue, photographic textures), procedural (box furniture, procedural materials) or "
                   "auto: catalogue when one is installed (`make assets`), else procedural; default auto")
    p.add_argument("--assets", metavar="DIR", help="folder (or archive) holding the Sweet Home 3D catalogues "
                   "(sweethome3d.jar, *.sh3f); default: $SEQPLANES_ASSETS, then data/assets/, "
                   "~/.cache/seqplanes/assets, /usr/share/sweethome3d")
    p.add_argument("--shutter-samples", type=int, default=1, metavar="N", help="N rays per pixel over the exposure, "
                   "at stratified sub-pixel positions (anti-aliased edges and texture; default 1: the pixel centre)")
    p.add_argument("--motion-blur", type=float, default=0.0, metavar="PX", help="half of the frames blurred by a "
                   "camera turn during the exposure of up to PX pixels (needs --shutter-samples >= 2; default 0)")
    p.add_argument("--near-views", type=float, default=0.0, metavar="F", help="share F of the sequences that start "
                   "close to a table, desk or shelf top, looking down at it (as at a desk), instead of across the "
                   "room (default 0)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_synth, outputs=("out",))


def _cmd_synth(args) -> int:
    from seqplanes.synth.render import Shutter
    from seqplanes.synth.trajectories import TrajectoryTargets
    from seqplanes.synth.writer import synth_dataset

    size = parse_size(args.size)
    if args.fov is not None and not 10.0 <= args.fov <= 150.0:
        raise InputError(f"--fov must be between 10 and 150 degrees, got {args.fov}")
    try:
        shutter = Shutter(args.shutter_samples, args.motion_blur)
    except ValueError as e:
        raise InputError(f"--shutter-samples / --motion-blur: {e}") from None
    try:
        TrajectoryTargets(near_views=args.near_views)
    except ValueError as e:
        raise InputError(f"--near-views: {e}") from None
    check_io(args, {"output folder": args.out}, folder_outputs=("output folder",))
    paths = synth_dataset(args.out, args.sequences, args.frames, args.mode, size, seed=args.seed, fov_deg=args.fov,
                          progress=progress_factory(args.quiet), style=args.style, assets=args.assets,
                          shutter=shutter, near_views=args.near_views)
    if not args.quiet:
        print(f"wrote {len(paths)} sequence(s) of {args.frames} frames ({args.mode}, {size[0]}x{size[1]}) to "
              f"{args.out}")
    return 0


def _add_train(sub) -> None:
    p = sub.add_parser(
        "train", help="train the network: phase 1 (monocular) or phase 2 (pairs); resumable, DDP under torchrun",
        description="Train PlaneRecTR++ on synthetic scenes (generated on the fly from a seed range) or on sequence "
        "folders. Run under `torchrun --nproc_per_node K` for DistributedDataParallel (gloo on CPU, nccl on GPU).",
    )
    p.add_argument("--out", help="new run folder: run.json, metrics.jsonl, checkpoints/, weights.safetensors")
    p.add_argument("--resume", metavar="DIR",
                   help="continue the run in DIR from its latest checkpoint (its configs and data come from DIR)")
    p.add_argument("--phase", choices=("mono", "pair"), default="mono",
                   help="mono = phase 1 (single views), pair = phase 2 (pairs; from --init or from scratch)")
    p.add_argument("--model-size", choices=PRESETS,
                   help="network size (default cpu; with --init, the weights' own config is used)")
    # the spelling before --model-size (reconstruct --preset names fusion options): kept one release, with a warning
    p.add_argument("--preset", dest="old_preset", choices=PRESETS, help=argparse.SUPPRESS)
    p.add_argument("--init", metavar="WEIGHTS", help="start from these weights (e.g. phase 1's weights.safetensors)")
    src = p.add_argument_group("data (synthetic by default)")
    src.add_argument("--synth-seed", type=int, default=0, help="first synthetic scene seed (default 0)")
    src.add_argument("--num", type=int, default=100_000, help="synthetic samples in the seed range (default 100000)")
    src.add_argument("--size", help="training resolution WxH, multiples of 32 (default: with --init the resolution "
                     "those weights were trained at, else 256x192)")
    src.add_argument("--mode", default="sparse", choices=("sparse", "video", "mix"),
                     help="synthetic pairs: sparse, video, or mix (a --video-fraction of the rooms gives video pairs, "
                     "the rest sparse pairs; default sparse)")
    src.add_argument("--video-fraction", type=float, metavar="F", help="--mode mix: fraction of video pairs")
    src.add_argument("--max-offset", type=int, metavar="D",
                     help="video pairs are frames 0 and d of a scan, d uniform in 1..D (default 5 with --mode mix, "
                     "else 1: adjacent frames)")
    src.add_argument("--reuse", type=int, default=1, metavar="K",
                     help="render synthetic pairs ahead into shards (a producer process) and train on each K times, "
                     "with a fresh order and augmentation each time (default 1: rendered in the loop)")
    src.add_argument("--shards", metavar="DIR",
                     help="shard folder (default OUT/shards with --reuse > 1; also made ahead at --reuse 1)")
    src.add_argument("--shard-size", type=int, default=32, help="pairs per shard (default 32)")
    src.add_argument("--keep-shards", action="store_true",
                     help="keep used shards (a --shards folder shared by several runs); default: deleted behind")
    src.add_argument("--style", default="auto", choices=STYLES, help="synthetic rooms: catalogue (furnished from "
                     "the Sweet Home 3D catalogue), procedural, or auto (catalogue when installed, see `make assets`); "
                     "default auto")
    src.add_argument("--assets", metavar="DIR", help="folder holding the Sweet Home 3D catalogue (see synth --help)")
    src.add_argument("--shutter-samples", type=int, default=1, metavar="N",
                     help="synthetic frames: N rays per pixel over the exposure, at stratified sub-pixel positions "
                     "(anti-aliased edges and texture, as a real sensor integrates; default 1: the pixel centre)")
    src.add_argument("--motion-blur", type=float, default=0.0, metavar="PX",
                     help="synthetic frames: half of them blurred by a camera turn during the exposure of up to PX "
                     "pixels at the training size (needs --shutter-samples >= 2; default 0)")
    src.add_argument("--near-views", type=float, default=0.0, metavar="F",
                     help="synthetic pairs: share F of the rooms' paths that start close to a table, desk or shelf "
                     "top, looking down at it, instead of across the room (default 0)")
    src.add_argument("--data", metavar="DIR", help="train on sequence folders under DIR instead")
    src.add_argument("--dataset", choices=("scannetv2", "mp3d", "scannetv1"),
                     help="train on a public split instead (docs/datasets.md); its folder is --root")
    src.add_argument("--root", metavar="DIR", help="folder of the --dataset")
    src.add_argument("--split", default="train", help="split of the --dataset (default train)")
    opt = p.add_argument_group("optimisation")
    opt.add_argument("--steps", type=int, help="total optimizer steps (default 1000)")
    opt.add_argument("--batch", type=int, default=8, help="frames (mono) or pairs (pair) per step and rank")
    opt.add_argument("--lr", type=float, default=1e-4)
    opt.add_argument("--warmup", type=int, default=100, help="linear warm-up steps")
    opt.add_argument("--clip", type=float, default=0.01, help="gradient-norm clip (0 = off)")
    opt.add_argument("--corr-weight", type=float, default=0.0,
                     help="auxiliary correspondence loss on C from ground-truth plane ids (0 = the paper's pose-only)")
    opt.add_argument("--backbone-lr-mult", type=float, default=0.1,
                     help="backbone learning-rate factor (paper 0.1 for an ImageNet backbone; 1 from scratch)")
    opt.add_argument("--mono-weight", type=float, default=0.1,
                     help="phase 2: weight of the monocular losses beside the pose loss (paper 0.1, after phase 1; "
                     "from scratch a larger weight lets the plane heads learn)")
    opt.add_argument("--seed", type=int, default=0)
    opt.add_argument("--photometric", choices=("default", "strong"), default="default",
                     help="pair-phase colour augmentation: default (jitter, grey, blur), or strong (wider jitter, "
                     "per-channel white balance, tone curve, sensor noise: domain randomisation for real frames)")
    opt.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                     help="auto (default): bf16 where the device computes in bfloat16 (a CPU with AMX or AVX-512 "
                     "BF16, a CUDA device that supports it), else fp32; bf16: the forward under bfloat16 autocast, "
                     "attention, heads and pair head in float32, losses, gradients and optimiser in float32 (1.12x "
                     "faster per step on the cpu preset with AMX, loss unchanged within run-to-run noise; ~7x slower "
                     "where bfloat16 is emulated); fp32: no autocast")
    run = p.add_argument_group("running")
    run.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (default 500)")
    run.add_argument("--log-every", type=int, help="steps between metrics lines (default 10)")
    run.add_argument("--max-minutes", type=float, help="stop cleanly (final checkpoint) after this many minutes")
    run.add_argument("--workers", type=int, help="DataLoader worker processes (default 0)")
    run.add_argument("--threads", type=int, help="torch CPU threads per process (not kept by --resume: pass it "
                     "again; one per rank is the recommended layout)")
    run.add_argument("--device", default="auto", help="auto, cpu or cuda")
    run.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train, outputs=("out",))


def _model_size(args) -> str | None:
    """``--model-size``, or its old spelling ``train --preset`` (accepted for one release, with a warning)."""
    if args.old_preset is None:
        return args.model_size
    if args.model_size is not None and args.model_size != args.old_preset:
        raise InputError(f"--preset {args.old_preset} and --model-size {args.model_size} disagree; give --model-size")
    log.warning("warning: train --preset is deprecated and goes in the next release; it is --model-size now "
                "(reconstruct --preset names fusion options)")
    return args.old_preset


def _cmd_train(args) -> int:
    from seqplanes.train import loop
    from seqplanes.train.losses import LossConfig

    set_threads(args.threads)
    model_size = _model_size(args)
    if bool(args.out) == bool(args.resume):
        raise InputError("pass either --out DIR (a new run) or --resume DIR (continue one), not both or neither")
    out = args.out or args.resume
    if args.out:
        check_io(args, {"--out run folder": args.out}, folder_outputs=("--out run folder",))
    overrides = {"steps": args.steps, "workers": args.workers, "checkpoint_every": args.checkpoint_every,
                 "log_every": args.log_every}
    config = data = None
    if not args.resume:
        W, H = network_input_size(args.size, args.init) if args.size or args.init else loop.DataSpec.size
        if args.dataset and args.data:
            raise InputError("pass either --data DIR (sequence folders) or --dataset NAME --root DIR, not both")
        if args.dataset and not args.root:
            raise InputError("--dataset NAME needs --root DIR (the dataset's folder); see docs/datasets.md")
        source = "dataset" if args.dataset else ("folder" if args.data else "synth")
        data = loop.DataSpec(source=source, synth_seed=args.synth_seed, num=args.num, size=(W, H), mode=args.mode,
                             data=args.root if args.dataset else args.data, dataset=args.dataset, split=args.split,
                             style=args.style, assets=args.assets,
                             video_fraction=args.video_fraction, max_offset=args.max_offset, reuse=args.reuse,
                             shards=args.shards, shard_size=args.shard_size, keep_shards=args.keep_shards,
                             shutter_samples=args.shutter_samples, motion_blur_px=args.motion_blur,
                             near_views=args.near_views)
        config = loop.TrainConfig.for_phase(
            args.phase, batch=args.batch, lr=args.lr, warmup_steps=args.warmup, clip_norm=args.clip, seed=args.seed,
            backbone_lr_mult=args.backbone_lr_mult, precision=args.precision, photometric_preset=args.photometric,
            loss=LossConfig(w_corr=args.corr_weight, mono_weight_in_pairs=args.mono_weight),
            **{k: v for k, v in overrides.items() if v is not None},
        )
    summary = loop.run(out, preset=model_size, init=args.init, data=data, config=config, resume=bool(args.resume),
                       overrides=overrides, max_minutes=args.max_minutes, device=args.device,
                       progress=progress_factory(args.quiet))
    last = summary["last"]
    terms = " ".join(f"{k}={v:.4g}" for k, v in last.items() if k not in ("step", "time", "lr"))
    print(f"trained to step {summary['step']}{' (stopped by --max-minutes)' if summary['stopped_early'] else ''} "
          f"in {summary['wall_s']:.0f} s: {terms}")
    print(f"weights: {out}/weights.safetensors")
    return 0


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="parameters, GFLOPs and CPU latency of the network per preset and size")
    p.add_argument("--presets", default="paper,cpu", help=f"comma-separated presets: {', '.join(PRESETS)}")
    p.add_argument("--sizes", default="256x192,640x480", help="comma-separated input sizes WxH (multiples of 32)")
    p.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (median)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_bench, outputs=("json",))


def _cmd_bench(args) -> int:
    from seqplanes.eval.flops import bench, format_table
    from seqplanes.io.atomic import write_json_atomic

    presets = [v.strip() for v in args.presets.split(",") if v.strip()]
    bad = [v for v in presets if v not in PRESETS]
    if bad or not presets:
        raise InputError(f"--presets {args.presets!r}: choose from {', '.join(PRESETS)}")
    sizes = [parse_size(v) for v in args.sizes.split(",") if v.strip()]
    odd = [f"{w}x{h}" for w, h in sizes if w % 32 or h % 32]
    if odd or not sizes:
        raise InputError(f"--sizes {args.sizes!r}: width and height must be multiples of 32 (e.g. 256x192)")
    if args.repeats < 1:
        raise InputError("--repeats must be at least 1")
    set_threads(args.threads)
    check_io(args, {"--json report": args.json})
    report = bench(presets, sizes, repeats=args.repeats, progress=progress_factory(args.quiet))
    report["threads"] = args.threads
    print(format_table(report))
    if args.json:
        write_json_atomic(args.json, report)
    return 0


# --- reconstruct / export-colmap (input, scene files, rerun, preview, COLMAP check) --------------------------


def _add_reconstruct(sub) -> None:
    p = sub.add_parser(
        "reconstruct", help="planar 3D scene from an image sequence or a video: scene.glb + scene.json (+ .rrd, "
        "preview, COLMAP)",
        description="Reconstruct planes and camera poses from a sequence folder (rgb/ + cameras.json), a bare "
        "folder of images or a video file (mp4, mov, mkv, webm: frames chosen where the view has moved, blurred and "
        "repeated frames skipped). Writes OUTPUT (.glb) and scene.json beside it (same stem); nothing is written "
        "when the input is bad (exit code 2), and the input is never modified.",
    )
    p.add_argument("input", help="sequence folder (rgb/ + cameras.json), a folder of PNG/JPEG/HEIC images, or a video "
                   "(mp4, mov, mkv, webm); no K: the EXIF focal length, else estimated from the frames")
    _add_scene_output(p)
    p.add_argument("--weights", metavar="NAME|PATH", help="weights name (the shipped seqplanes-cpu; in a "
                   "checkout also the earlier releases in weights/, e.g. v7) or a .safetensors file (default: "
                   "seqplanes-cpu)")
    p.add_argument("--size", metavar="WxH", help="network input size, multiples of 32 (default: the resolution "
                   "the weights were trained at, else 256x192); K is scaled with the images")
    k = p.add_mutually_exclusive_group()
    k.add_argument("--intrinsics", metavar="FILE", help="intrinsics: a 3x3 matrix or 'fx fy cx cy' (overrides "
                   "cameras.json)")
    k.add_argument("--fov", type=float, metavar="DEG", help="horizontal field of view in degrees (principal point "
                   "at the centre)")
    p.add_argument("--stride", type=int, help="use every S-th frame (default 1; a video: every S-th decoded frame "
                   "instead of the frames chosen by content)")
    p.add_argument("--fps", type=float, metavar="F", help="a video: at most F frames per second of its timestamps "
                   "instead of the frames chosen by content")
    p.add_argument("--max-frames", type=int, metavar="N", help="use at most N frames (after --stride / --fps)")
    p.add_argument("--gt-poses-tum", metavar="FILE", help="ground-truth poses in TUM format (timestamp tx ty tz qx "
                   "qy qz qw, camera-to-world), matched to frames by timestamp = file stem (a video: the frame's time "
                   "in seconds); pose errors are reported")
    p.add_argument("--rrd", metavar="PATH", help="write a rerun recording (frame timeline; a video also has a time "
                   "timeline in seconds)")
    p.add_argument("--rerun", action="store_true", help="open the rerun viewer when a display exists (else write "
                   "SCENE.rrd and say how to open it)")
    p.add_argument("--preview", metavar="PNG", help="write a rendered picture: bird's-eye and first-camera views")
    p.add_argument("--colmap", action="store_true", help="also run COLMAP (pycolmap, SIFT on CPU, same fixed K) and "
                   "compare its poses with ours and with ground truth")
    p.add_argument("--colmap-model", metavar="DIR", help="compare with an existing COLMAP model instead of running it")
    p.add_argument("--colmap-runs", type=int, default=3, metavar="N",
                   help="with --colmap: run COLMAP's mapper N times (seeds 0 .. N-1) on the same features and report "
                   "the run of the most frames registered and the lowest reprojection error, and whether they agree "
                   "(default 3; one run now and then breaks)")
    p.add_argument("--poses", choices=("auto", "network", "keypoints"),
                   help="pair poses: auto (default) verifies the network's pose of every pair against SIFT keypoint "
                   "matches and takes the keypoint pose where the rule of docs/architecture.md trusts it; network "
                   "(the paper's pipeline; the default with --oracle, whose poses are exact); keypoints (whenever "
                   "RANSAC finds a pose)")
    p.add_argument("--no-bridge", action="store_true", help="do not pose the pairs (i-2, i) that bridge an adjacent "
                   "pair the keypoints left to the network, nor the pairs that span a run of such pairs on video (by "
                   "default such a bridge, where keypoints pose it, carries the poses around the network's)")
    _add_fusion_flags(p)
    _add_texture_flags(p)
    p.add_argument("--save-predictions", metavar="FILE.npz", help="also save the network's and the keypoints' "
                   "predictions, so `seqplanes fuse FILE.npz` can re-run fusion with other options without the network")
    p.add_argument("--oracle", action="store_true", help="testing/diagnostics: use the ground-truth predictor "
                   "(needs a synthetic sequence with planes/ and planes.json) instead of the network")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars and no summary (for scripts)")
    p.set_defaults(func=_cmd_reconstruct, outputs=("output", "rrd", "preview", "save_predictions"))


def _add_scene_output(p) -> None:
    """-o SCENE.glb of reconstruct and fuse (scene.json goes beside it)."""
    p.add_argument("-o", "--output", required=True, metavar="SCENE.glb", help="output GLB; SCENE.json goes beside it")


def _add_fusion_flags(p) -> None:
    """--preset and the fusion flags over it, shared by reconstruct and fuse."""
    from seqplanes.pipeline import PRESETS

    p.add_argument("--preset", choices=tuple(PRESETS), default="default", help="named option set (default "
                   "default): fast = the network's poses only, no keypoints (the paper's pipeline); default = "
                   "keypoint-verified poses on adjacent pairs; accurate = default plus pairs (i, i+2), SIFT from "
                   "octave -1 and plane-based refinement (better scenes, 1.4-7x slower). The flags "
                   "below switch parts on over it")
    p.add_argument("--refine", action="store_true", help="per-pair plane-based pose refinement (of the pairs whose "
                   "pose is the network's)")
    _add_adjust_flag(p)
    _add_bundle_flag(p)
    _add_multiview_flag(p)
    _add_points_flag(p)
    _add_keep_single_flag(p)


def _add_adjust_flag(p) -> None:
    """``--adjust``, unlisted: accepted for one release and ignored with a warning (:func:`_reconstruct_options`)."""
    p.add_argument("--adjust", action="store_true", help=argparse.SUPPRESS)


def _add_bundle_flag(p) -> None:
    p.add_argument("--no-bundle", action="store_true", help="no keypoint bundle adjustment (by default every camera "
                   "is refined against the keypoint tracks of the whole sequence, metric scale from the network, and "
                   "each frame's planes are brought to the solved points; docs/architecture.md, Keypoint bundle "
                   "adjustment)")


def _add_multiview_flag(p) -> None:
    p.add_argument("--no-multiview", action="store_true", help="keep the network's frame planes and segments (by "
                   "default each is chosen, refined and re-drawn by its agreement with the neighbouring frames' "
                   "pixels through the plane's homography; docs/architecture.md, Multi-view planes)")


def _add_points_flag(p) -> None:
    p.add_argument("--points", action="store_true", help="also the surfaces no plane explains (sofas, plants) as "
                   "coloured points from a depth sweep of their pixels: a 'points' node in the GLB and in the "
                   "recording (slower; needs the multi-view planes)")


def _add_texture_flags(p) -> None:
    t = p.add_mutually_exclusive_group()
    t.add_argument("--texture-size", type=int, metavar="N", help="the planes' texture atlas is at most N x N pixels "
                   "(default 4096); each plane is textured from the frames that see it best (docs/architecture.md, "
                   "Textured planes)")
    t.add_argument("--no-texture", action="store_true", help="flat colours: one mean colour per plane, no texture")


def _add_keep_single_flag(p) -> None:
    p.add_argument("--keep-single-frame-planes", action="store_true", help="keep the planes only one frame has "
                   "even where a paired frame sees confirmed surfaces (by default they are left out as spurious; "
                   "docs/architecture.md, Single-frame planes)")


def _reconstruct_options(args, poses: str | None = None):
    """The ``--preset`` option set (default: the defaults) with ``--refine``,
    ``--keep-single-frame-planes``, ``--no-bridge`` and ``poses`` over it."""

    from seqplanes.pipeline import ReconstructOptions

    options = ReconstructOptions.preset(getattr(args, "preset", "default"))
    changes = {}
    if args.refine:
        changes["refine"] = dataclasses.replace(options.refine, enabled=True)
    if getattr(args, "adjust", False):
        log.warning("warning: --adjust is deprecated and does nothing; it goes in the next release (the global "
                    "adjustment was removed: on top of the keypoint bundle adjustment it did not improve the poses "
                    "or the scenes it was measured on; docs/architecture.md, Global adjustment)")
    if getattr(args, "no_bundle", False):
        changes["bundle"] = dataclasses.replace(options.bundle, enabled=False)
    if getattr(args, "no_multiview", False):
        changes["multiview"] = dataclasses.replace(options.multiview, enabled=False)
    elif getattr(args, "points", False):
        changes["multiview"] = dataclasses.replace(options.multiview, points=True)
    if getattr(args, "no_texture", False):
        changes["texture"] = dataclasses.replace(options.texture, enabled=False)
    elif getattr(args, "texture_size", None) is not None:
        changes["texture"] = dataclasses.replace(options.texture, max_size=args.texture_size)
    if getattr(args, "keep_single_frame_planes", False):
        changes["merge"] = dataclasses.replace(options.merge, drop_unconfirmed=False)
    verify = {"poses": poses} if poses is not None else {}
    if getattr(args, "no_bridge", False):
        verify["bridge"] = False
        verify["gap_bridge_frames"] = 0
    if verify:
        changes["verify"] = dataclasses.replace(options.verify, **verify)
    return dataclasses.replace(options, **changes)


def _output_paths(args):
    """The files this run writes (:class:`seqplanes.io.export.ScenePaths`): a .glb output and its siblings, none of
    them an input, inside the input folder or another output (checked without writing; writability is checked once
    the input is known to be good)."""
    from seqplanes.io.export import ScenePaths
    from seqplanes.io.rerun_log import display_available

    rrd = getattr(args, "rrd", None) or (getattr(args, "rerun", False) and not display_available())
    predictions = getattr(args, "save_predictions", None)
    paths = ScenePaths.beside(args.output, rrd=rrd, preview=args.preview, predictions=predictions)
    labels = {"output": "output", "scene.json output": "scene.json output", "recording": "recording (--rrd)",
              "preview picture": "--preview picture", "predictions file": "--save-predictions file"}
    check_io(args, {labels[k]: p for k, p in paths.files().items()})
    return paths


def network_input_size(size_arg: str | None, weights_name) -> tuple[int, int]:
    """``--size`` if given, else the resolution recorded in the weights (``weights.trained_input_size``)."""
    if size_arg:
        return parse_size(size_arg)
    from seqplanes.model import weights

    return weights.trained_input_size(weights_name)


# the pipeline's fine timings (Scene.timings keys) grouped into the stages users see; every key but "total" has one
STAGE_GROUPS = {"reading": ("reading", "read"), "calibration": ("calibration",), "encoding": ("encode", "summarize"),
                "keypoints": ("keypoints",),
                "pairing": ("pair", "verify", "refine", "track_pairs"),
                "fusion": ("chain", "bundle", "tracks", "reassociate", "planes", "extents"),
                "multi-view planes": ("multiview",), "texture": ("texture",),
                "colmap": ("colmap",), "writing": ("writing",)}


def _stage_times(timings: dict) -> dict[str, float]:
    """The pipeline's fine timings grouped into the stages users see (:data:`STAGE_GROUPS`)."""
    return {stage: sum(float(timings.get(k, 0.0)) for k in keys) for stage, keys in STAGE_GROUPS.items()
            if any(k in timings for k in keys)}


def _pose_line(label: str, r: dict | None, unit: str) -> str:
    if r is None:
        return f"  {label}: fewer than 2 frames in common, no errors"
    return (f"  {label}: ATE {r['ate']:.3f} {unit} (Sim(3)-aligned, {r['frames']} frames); per pair ({r['pairs']}): "
            f"median rotation {r['rel_rot_deg_median']:.2f} deg, translation {r['rel_t_median']:.3f} {unit}, "
            f"translation direction {r['rel_tdir_deg_median']:.1f} deg")


def _video_line(video: dict) -> str:
    """How a video's frames were chosen (``RunReport.video``), one line of the summary."""
    rule = {"content": "where the view moved", "stride": f"--stride {video['options'].get('stride')}",
            "fps": f"--fps {video['options'].get('fps')}"}.get(video["rule"], video["rule"])
    dropped = ", ".join(f"{v} {k}" for k, v in video["dropped"].items() if v and k in ("duplicate", "blurred"))
    turned = f", turned {video['rotation_deg']} deg upright" if video["rotation_deg"] else ""
    return (f"  video: {video['kept']} of {video['decoded']} decoded frames kept ({rule}"
            f"{'; dropped ' + dropped if dropped else ''}){turned}, {video['seconds']:.1f} s")


def format_summary(scene, paths: dict, wall_s: float) -> str:
    """The end-of-run summary: counts, time per stage, pose errors against GT and COLMAP when known."""
    report = scene.report
    K = scene.K
    bundle = report.bundle or {}
    refined = (f", focal refined by the bundle adjustment from {bundle['focal_px_before']:.1f}"
               if bundle.get("focal_px_before") is not None else "")
    lines = [f"{scene.num_frames} frames ({scene.width}x{scene.height}, K from {report.intrinsics_source or '?'}"
             f"{refined}: fx {K[0, 0]:.1f}, fy {K[1, 1]:.1f}, cx {K[0, 2]:.1f}, cy {K[1, 2]:.1f}), "
             f"{len(scene.pairs)} pairs, {len(scene.tracks)} plane tracks"
             + (f" ({no_extent} without an extent left out)" if (no_extent := (report.tracks or {}).get(
                 "no_extent_dropped")) else "")
             + f" [{report.predictor_name or report.predictor_class or '?'}]"]
    if scene.num_frames == 1:
        lines[0] += " (single view)"
    if report.video is not None:
        lines.append(_video_line(report.video))
    if report.pose_sources is not None:
        bridged = f"; {report.bridges} bridging pairs around network-posed ones" if report.bridges else ""
        lines.append("  pair poses: " + ", ".join(f"{v} {k}" for k, v in report.pose_sources.items() if v) + bridged)
    b = report.bundle
    if b is not None:
        lines.append(f"  bundle adjustment: {b['reason']}" if b.get("reason") else
                     f"  bundle adjustment: {b['tracks']} keypoint tracks ({b['multi_view_tracks']} in 3+ frames), "
                     f"reprojection RMS {b['rms_px_before']:.2f} -> {b['rms_px_after']:.2f} px, planes of "
                     f"{b['frames_rescaled']} frames brought to the points"
                     + (f"; {b['slow_pairs']} near-pure rotation pairs of slow motion solved from their tracks"
                        if b.get("slow_pairs") else "")
                     + (f", started from rotations of {b['rotations_averaged']} frames averaged over "
                        f"{b['relative_rotations']} relative ones ({b['relative_rotations_from_tracks']} from frames 4 "
                        f"and 8 apart; up to {b['rotation_change_deg']:.1f} deg from the chain's)"
                        if b.get("rotations_averaged") else ""))
    mv = report.multiview
    if mv is not None:
        lines.append(f"  multi-view planes: {mv['refined']} of {mv['planes']} frame planes refined by the pixels, "
                     f"{mv['kept_texture']} kept the network's (too little texture), {mv['kept_score']} kept it (no "
                     f"better hypothesis; {mv['dropped']} of them contradicted and left out), {mv['merged']} merged; "
                     f"{100 * mv['relabelled']:.0f}% of the pixels re-segmented; median ZNCC "
                     f"{mv['zncc_before']:.2f} -> {mv['zncc_after']:.2f}")
        tr = report.tracks or {}
        if "carved" in tr:
            lines.append(f"  free space: {tr.get('seen_through_dropped', 0)} plane tracks the frames around them see "
                         f"through left out"
                         + (f", {tr['single_frame_dropped']} single-frame planes their neighbours did not confirm"
                            if tr.get("single_frame_dropped") else "")
                         + f"; {tr['carved']} cut where they are seen through "
                         f"({100 * tr['carved_area_share']:.0f}% of their area, {tr['carved_away']} cut whole)"
                         + (f"; {tr['small_dropped']} fragments under the minimum area left out"
                            if tr.get("small_dropped") else "")
                         + (f"; {tr['coplanar_joined']} joined to a track of the same surface beside them"
                            if tr.get("coplanar_joined") else ""))
    tex = report.texture
    if tex is not None and tex["planes"]:
        lines.append(f"  textures: {tex['planes']} planes in a {tex['atlas'][0]}x{tex['atlas'][1]} atlas, median "
                     f"{tex['px_per_m_median']:.0f} px/m, {100 * tex['seen']:.0f}% of the texels seen by a frame")
    times = _stage_times(scene.timings)
    if "keypoints" in times and ((scene.info.get("options") or {}).get("sift") or {}).get("beside_encoding"):
        # their seconds overlap the encoding's, so the stages add up to more than the total
        times = {("keypoints (beside the encoding)" if k == "keypoints" else k): v for k, v in times.items()}
    lines.append("  time: " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items()) + f", total {wall_s:.2f} s")
    if scene.gt_world_from_cam is not None:
        lines.append(_pose_line("ours vs ground truth", report.pose_errors, "m"))
    col = report.colmap
    if col is not None:
        if "error" in col:
            lines.append(f"  COLMAP failed: {col['error']}")
        else:
            src = f"model {col['model_dir']}" if col.get("model_dir") else \
                f"{sum(col['timings'].values()):.1f} s"
            reproj = col["mean_reprojection_error_px"]
            lines.append(f"  COLMAP ({src}): {col['registered']}/{col['frames']} frames registered, "
                         f"{col['num_points']} points" + (f", {reproj:.2f} px" if reproj == reproj else ""))
            if col["unregistered"]:
                lines.append(f"    not registered: {', '.join(col['unregistered'])}")
            if "vs_gt" in col:
                lines.append("  " + _pose_line("COLMAP vs ground truth", col["vs_gt"], "m"))
            lines.append("  " + _pose_line("COLMAP vs ours", col["vs_ours"], "(our units)"))
            if "runs" in col:
                lines.append(_colmap_runs_line(col))
    lines.append("  wrote " + ", ".join(str(p) for p in paths.values()))
    return "\n".join(lines)


def _colmap_runs_line(col: dict) -> str:
    """How COLMAP's runs with different seeds agree (``eval.trajectory.colmap_report``)."""
    seeds = ", ".join(str(r["seed"]) for r in col["runs"])
    if max(r["registered"] for r in col["runs"]) < 3:
        return f"  COLMAP's mapper with seeds {seeds}: no run posed 3 frames or more"
    spread = col["runs_disagreement"]
    agree = ("some of them share too few posed frames to be compared" if spread is None else
             "they differ by under 0.1% of its path" if spread < 0.001 else
             f"they differ by up to {100 * spread:.1f}% of its path")
    line = (f"  COLMAP's mapper with seeds {seeds}: the run of seed {col['seed']} is shown (of those that registered "
            f"the most frames, the one of the lowest reprojection error); {agree}")
    if not col["consistent"]:
        px = [r.get("mean_reprojection_error_px", math.nan) for r in col["runs"]]
        ours = ", ".join(f"seed {r['seed']} {r['ate_vs_ours']:.3g}" + ("" if math.isnan(e) else f" ({e:.2f} px)")
                         for r, e in zip(col["runs"], px))
        line += (f"\n  warning: COLMAP's runs disagree, so COLMAP is no reliable reference on these frames (its ATE "
                 f"against ours, our units, and its reprojection error: {ours})")
    return line


def _cmd_reconstruct(args) -> int:
    import time

    from seqplanes import jobs
    from seqplanes.io.rerun_log import display_available

    t_start = time.perf_counter()
    if args.colmap_runs < 1:
        raise InputError(f"--colmap-runs must be at least 1, got {args.colmap_runs}")
    set_threads(args.threads)
    paths = _output_paths(args)
    options = _reconstruct_options(args, args.poses or ("network" if args.oracle else None))
    colmap_logging(args, needed=options.verify.poses != "network" or bool(args.colmap))
    spawn = bool(args.rerun) and display_available()
    scene = jobs.reconstruct_folder(
        args.input, paths, options=options, weights=args.weights, oracle=args.oracle,
        input_size=parse_size(args.size) if args.size else None, intrinsics=args.intrinsics, fov_deg=args.fov,
        stride=args.stride, max_frames=args.max_frames, fps=args.fps, gt_poses_tum=args.gt_poses_tum,
        colmap=args.colmap, colmap_model=args.colmap_model, colmap_runs=args.colmap_runs, spawn_viewer=spawn,
        progress=progress_factory(args.quiet))
    _print_summary(args, scene, paths, t_start, spawned=spawn)
    return 0


def _print_summary(args, scene, paths, t_start: float, *, spawned: bool = False) -> None:
    """The end-of-run summary of reconstruct and fuse (unless --quiet)."""
    import time

    if args.quiet:
        return
    print(format_summary(scene, paths.by_field(), time.perf_counter() - t_start))
    if getattr(args, "rerun", False) and not spawned:
        print(f"  no display for the rerun viewer; open the recording with: rerun {paths.rrd}")


def _add_fuse(sub) -> None:
    p = sub.add_parser(
        "fuse", help="re-run fusion on saved predictions (reconstruct --save-predictions): scene.glb + scene.json",
        description="Fuse the predictions a `seqplanes reconstruct --save-predictions FILE.npz` run saved (per-frame "
        "planes, verified pair poses and matches) into a scene again, without the network or the images, with "
        "other fusion options: --preset (its fusion part: refinement, merging; the pairs and their verification are "
        "the saved ones), --refine, --no-bundle, --no-multiview. Writes OUTPUT (.glb) and scene.json beside it, as "
        "reconstruct does; nothing is written when the input is bad (exit code 2).",
    )
    p.add_argument("predictions", help="predictions file (.npz) written by reconstruct --save-predictions")
    _add_scene_output(p)
    p.add_argument("--preview", metavar="PNG", help="write a rendered picture: bird's-eye and first-camera views "
                   "(without the first image, which the predictions do not keep)")
    _add_fusion_flags(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars and no summary (for scripts)")
    p.set_defaults(func=_cmd_fuse, outputs=("output", "preview"))


def _cmd_fuse(args) -> int:
    import time

    from seqplanes import jobs

    t_start = time.perf_counter()
    paths = _output_paths(args)
    scene = jobs.fuse_predictions(args.predictions, paths, options=_reconstruct_options(args),
                                  progress=progress_factory(args.quiet))
    _print_summary(args, scene, paths, t_start)
    return 0


def _add_export_colmap(sub) -> None:
    p = sub.add_parser("export-colmap", help="write a scene.json's cameras and poses as a COLMAP model",
                       description="Write one PINHOLE camera (our K) and one image per frame (cam_from_world = "
                       "inverse(world_from_cam)) as a COLMAP model that COLMAP and pycolmap read; no 3D points.")
    p.add_argument("scene", help="scene.json written by seqplanes reconstruct")
    p.add_argument("out", help="new (or empty) folder for cameras/images/points3D/rigs/frames files")
    p.add_argument("--text", action="store_true", help="write .txt files instead of .bin")
    p.set_defaults(func=_cmd_export_colmap, outputs=("out",))


def _cmd_export_colmap(args) -> int:
    from seqplanes.io import colmap, scene_json

    check_io(args, {"COLMAP model folder": args.out}, folder_outputs=("COLMAP model folder",))
    scene = scene_json.read_scene_json(args.scene)
    out = colmap.write_colmap_model(scene, args.out, text=args.text)
    print(f"wrote a COLMAP model of {scene.num_frames} images to {out}")
    return 0


# --- evaluate (the paper's metrics on held-out pairs, COLMAP two-view peer; single frames of ScanNetv1) --------


def _add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="the paper's metrics on held-out pairs (pose, plane AP, correspondence, segmentation, "
        "recall) or single frames",
        description="Evaluate the pair model on a held-out synthetic split generated from --synth-seed (use a seed "
        "never used in training), on sequence folders (--data) or on a public split (--dataset). Prints the paper's "
        "tables, writes them as JSON (--json; shares and recalls as fractions, AP in percent) and the recall curves "
        "as PNG (--plots). --dataset scannetv1 is single-view: PlaneRecTR's protocol (segmentation VI / RI / SC, "
        "per-pixel / per-plane depth and normal recall, plane parameter errors) over its frames. "
        "The scene protocol (--data SEQ --scene; the only one for a sequence folder with depth/ and poses but no "
        "plane ground truth, e.g. real RGB-D frames) reconstructs every --stride-th frame and reports scene depth "
        "(the fused plane meshes ray-cast into the ground-truth views after a similarity alignment of the trajectory, "
        "--align: "
        "coverage, delta1 with misses failing, AbsRel; on the used views and on the novel views the stride "
        "skipped), single-view planar depth against the ground-truth depth, and pose errors (ATE, per-pair "
        "rotation / translation).",
    )
    p.add_argument("--weights", metavar="NAME|PATH", help="weights name (the shipped seqplanes-cpu; in a "
                   "checkout also the earlier releases in weights/, e.g. v7) or a .safetensors file (default: "
                   "seqplanes-cpu)")
    p.add_argument("--oracle", action="store_true", help="score the ground truth itself (a check of the benchmark: "
                   "every metric must come out perfect; in the scene protocol about 1, the non-planar surfaces and "
                   "what no used frame saw being the rest)")
    src = p.add_argument_group("data (synthetic pairs by default)")
    src.add_argument("--synth-seed", type=int, default=1000, help="seed of the held-out synthetic split "
                     "(default 1000)")
    src.add_argument("--pairs", type=int, help="number of pairs (default 300; with --data / --dataset: at most, "
                     "default all)")
    src.add_argument("--mode", choices=("sparse", "video"), default="sparse", help="synthetic trajectory mode")
    src.add_argument("--style", choices=("procedural", "catalogue"), default="procedural", help="synthetic rooms of "
                     "the held-out split (default procedural, the split the model card reports; catalogue: rooms "
                     "furnished from the Sweet Home 3D catalogue, see `make assets`)")
    src.add_argument("--assets", metavar="DIR", help="folder holding the Sweet Home 3D catalogue (see synth --help)")
    src.add_argument("--size", metavar="WxH", help="evaluation resolution and (without --input-size) network "
                     "input size, multiples of 32 "
                     "(default: the resolution the weights were trained at, else 256x192)")
    src.add_argument("--input-size", metavar="WxH", help="network input size when it differs from --size, e.g. "
                     "--size 512x384 --input-size 128x96: COLMAP sees 512x384 images, the network its own 128x96 "
                     "(images resized as in reconstruct; default: --size)")
    src.add_argument("--data", metavar="DIR", help="sequence folder(s) with synthetic ground truth instead "
                     "(pairs.json pairs, else adjacent frames)")
    src.add_argument("--dataset", choices=("scannetv2", "mp3d", "scannetv1"), help="a public benchmark split "
                     "under --root instead (docs/datasets.md): scannetv2 / mp3d pairs with view 1 as the reference "
                     "frame, scannetv1 single frames; ground truth at its own resolution, --size is then the "
                     "network input size only")
    src.add_argument("--frames", type=int, help="with --dataset scannetv1: at most this many frames (default all)")
    src.add_argument("--root", metavar="DIR", help="folder of the --dataset files")
    src.add_argument("--split", default="test", help="split of --dataset (default test)")
    sc = p.add_argument_group("scene protocol (--data SEQ: a sequence folder with depth/ and world_from_cam)")
    sc.add_argument("--scene", action="store_true", help="reconstruct SEQ and score scene depth, single-view planar "
                    "depth and poses instead of the pair benchmark (automatic when SEQ has depth/ but no planes/ + "
                    "planes.json)")
    sc.add_argument("--stride", type=int, help="reconstruct every S-th frame; the frames in between are the novel "
                    "views of scene depth (default 1: no novel views)")
    sc.add_argument("--max-frames", type=int, metavar="N", help="reconstruct at most N frames (after --stride)")
    sc.add_argument("--video", metavar="FILE", help="reconstruct the frames chosen from FILE, a video of SEQ's frames "
                    "(decoded frame k = SEQ's k-th frame), as reconstruct chooses them (by content, or --stride / "
                    "--fps), matched to SEQ's ground truth by video_frame")
    sc.add_argument("--fps", type=float, metavar="F", help="with --video: at most F frames per second")
    sc.add_argument("--align", choices=ALIGNMENTS, help=f"how scene depth aligns the trajectory to the ground "
                    f"truth (default {DEFAULT_ALIGNMENT}): views (scale from the spread of the camera centres, "
                    "rotation fitting centres and orientations together, an orientation error weighed by the "
                    "scene's median depth), centres (Umeyama on the camera centres only, as the ATE; its rotation "
                    "is undetermined about a straight path) or orientations (diagnostic: rotation from the camera "
                    "orientations alone, scale from the spread of the centres)")
    sc.add_argument("--refine", action="store_true", help="per-pair plane-based pose refinement (as reconstruct)")
    _add_keep_single_flag(sc)
    _add_adjust_flag(sc)
    _add_bundle_flag(sc)
    _add_multiview_flag(sc)
    _add_points_flag(sc)
    p.add_argument("--theta", type=float, help="correspondence threshold of the pair inference (default the "
                   "paper's for the split: " + ", ".join(f"{v:g} with --dataset {k}" for k, v in
                                                         THETA_BY_DATASET.items()) + f", else {DEFAULT_THETA:g})")
    p.add_argument("--colmap", action="store_true", help="also run COLMAP's two-view peer (SIFT on CPU, matching, "
                   "essential matrix with the known K) on the same pairs; failures count as failures")
    p.add_argument("--colmap-features", type=int, default=4096, help="SIFT features per image (default 4096)")
    p.add_argument("--poses", choices=("network", "keypoints", "auto"),
                   help="pose of each pair: network (the pair benchmark's default, the paper's protocol), keypoints "
                   "(SIFT + essential matrix whenever RANSAC finds one, else the network's) or auto (the verified "
                   "choice; the default of --scene, as reconstruct, and network there with --oracle); run the pair "
                   "benchmark once per value to compare them on the same pairs")
    p.add_argument("--json", metavar="FILE", help="write the summary (and per-pair errors) as JSON")
    p.add_argument("--plots", metavar="DIR", help="write depth_recall.png and normal_recall.png into DIR")
    p.add_argument("--name", default="seqplanes", help="method name in the tables")
    p.add_argument("--device", default="cpu", help="torch device of the network (default cpu)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_evaluate, outputs=("json", "plots"))


def _cmd_evaluate(args) -> int:
    from seqplanes import jobs
    from seqplanes.eval import benchmark, tables
    from seqplanes.io.atomic import check_writable_dir

    set_threads(args.threads)
    if args.oracle:
        size = parse_size(args.size or "256x192")
    else:
        from seqplanes.model import weights

        size = network_input_size(args.size, args.weights or weights.DEFAULT_WEIGHTS)
    if args.pairs is not None and args.pairs <= 0:
        raise InputError(f"--pairs must be positive, got {args.pairs}")
    if args.colmap_features <= 0:
        raise InputError(f"--colmap-features must be positive, got {args.colmap_features}")
    from seqplanes.eval.plots import RECALL_PLOTS

    outputs = {"--json summary": args.json} | ({f"--plots {name}": Path(args.plots) / name for name in RECALL_PLOTS}
                                               if args.plots else {})
    for what, path in check_io(args, outputs).items():
        check_writable_dir(path, what)
    if args.scene or _depth_only_sequence(args.data):
        return _evaluate_scene(args, size)
    scene_flags = [f for f, v in (("--stride", args.stride is not None), ("--max-frames", args.max_frames is not None),
                                  ("--video", args.video), ("--fps", args.fps is not None),
                                  ("--align", args.align), ("--refine", args.refine), ("--adjust", args.adjust),
                                  ("--no-bundle", args.no_bundle),
                                  ("--keep-single-frame-planes", args.keep_single_frame_planes)) if v]
    if scene_flags:
        raise InputError(f"{', '.join(scene_flags)} belong to the scene protocol: add --scene (with --data SEQ)")
    if args.dataset:
        from seqplanes.datasets import sample_kind

        if sample_kind(args.dataset) == "frame":
            return _evaluate_frames(args, size)
    if args.frames is not None:
        raise InputError("--frames counts the frames of a single-view split (--dataset scannetv1); count pairs "
                         "with --pairs")
    if args.dataset:
        pairs = jobs.public_pairs(args.dataset, args.root, args.split, args.pairs)
    elif args.data:
        pairs = benchmark.FolderPairs(args.data, size=size, max_pairs=args.pairs)
    else:
        pairs = jobs.synthetic_pairs(args.synth_seed, args.pairs or 300, size, args.mode, style=args.style,
                                     assets=args.assets)
    poses = args.poses or "network"
    colmap_logging(args, needed=args.colmap or poses != "network")
    if args.dataset:
        config = {"dataset": args.dataset, "root": str(args.root), "split": args.split}
    else:
        config = {"data": str(args.data)} if args.data else {"synth_seed": args.synth_seed, "mode": args.mode,
                                                             "style": args.style}
    summary = jobs.evaluate_pairs(
        pairs, weights=args.weights, input_size=parse_size(args.input_size) if args.input_size else size,
        theta=args.theta, oracle=args.oracle, poses=poses, colmap=args.colmap, colmap_features=args.colmap_features,
        colmap_threads=args.threads or 1, device=args.device, config={"size": list(size)} | config,
        progress=progress_factory(args.quiet))
    predictor_name = summary["config"]["predictor"]
    print(tables.format_tables(summary, args.name))
    timing = summary["timing"]
    print(f"\n{summary['pairs']} pairs; {predictor_name}: {timing['predictor_s_per_pair']:.3f} s per pair"
          + (f", COLMAP two-view: {timing['colmap_s_per_pair']:.3f} s per pair" if args.colmap else ""))
    _write_evaluation(args, summary)
    return 0


def _depth_only_sequence(data: str | None) -> bool:
    """``--data`` is one sequence folder without plane ground truth: the scene protocol is all it can have."""
    from seqplanes.eval.sequence import has_plane_ground_truth

    return bool(data) and (Path(data) / "cameras.json").is_file() and not has_plane_ground_truth(data)


def _evaluate_scene(args, size: tuple[int, int]) -> int:
    """``evaluate --data SEQ --scene``: reconstruct SEQ, then scene depth, single-view planar depth, pose errors."""
    from seqplanes.eval import tables
    from seqplanes.io.atomic import write_json_atomic

    if not args.data or args.dataset:
        raise InputError("the scene protocol (--scene) runs on one sequence folder: give --data SEQ, not --dataset")
    unused = [f for f, v in (("--pairs", args.pairs is not None), ("--frames", args.frames is not None),
                             ("--colmap", args.colmap), ("--plots", args.plots)) if v]
    if unused:
        raise InputError(f"{', '.join(unused)} belong to the pair benchmark, not to the scene protocol of --data "
                         f"{args.data}")
    from seqplanes import jobs

    poses = args.poses or ("network" if args.oracle else "auto")  # as reconstruct: the scene a user gets
    colmap_logging(args, needed=poses != "network")
    summary = jobs.evaluate_scene(
        args.data, weights=args.weights, input_size=parse_size(args.input_size) if args.input_size else size,
        theta=args.theta, oracle=args.oracle, options=_reconstruct_options(args, poses),
        stride=args.stride, max_frames=args.max_frames, video=args.video, fps=args.fps,
        align=args.align or DEFAULT_ALIGNMENT, device=args.device, progress=progress_factory(args.quiet))
    predictor_name = summary["config"]["predictor"]
    print(tables.scene_tables(summary, args.name))
    print(_mesh_3d_line(summary.get("mesh_3d")))
    timing = summary["timing"]
    print(f"\nreconstruct {timing['reconstruct_s']:.1f} s, scene depth {timing['scene_depth_s']:.1f} s, "
          f"3D metrics {timing.get('mesh_3d_s', 0.0):.1f} s ({predictor_name})")
    if args.json:
        write_json_atomic(args.json, summary)
        print(f"wrote {args.json}")
    return 0


def _mesh_3d_line(mesh: dict | None) -> str:
    """The summary line of the 3D metrics of ``evaluate --scene`` (``eval.mesh_metrics``)."""
    if mesh is None or mesh["used_views"] is None:
        return "\n3D metrics: no valid ground-truth depth"
    parts = []
    for name, m in (("used views", mesh["used_views"]), ("all views", mesh["all_views"])):
        if m is not None:
            parts.append(f"{name}: F-score {m['fscore']:.3f} (precision {m['precision']:.3f}, recall "
                         f"{m['recall']:.3f}), accuracy {100 * m['accuracy_m']:.1f} cm, completeness "
                         f"{100 * m['completeness_m']:.1f} cm, chamfer {100 * m['chamfer_m']:.1f} cm")
    return (f"\n3D metrics (fused planes against the depth maps fused on a {100 * mesh['voxel_m']:.0f} cm grid, "
            f"at {100 * mesh['threshold_m']:.0f} cm; AirPlanes' protocol): " + "; ".join(parts))


def _write_evaluation(args, summary: dict) -> None:
    """The --json summary and the --plots recall curves of an evaluation."""
    from seqplanes.eval import plots
    from seqplanes.io.atomic import write_json_atomic

    if args.json:
        write_json_atomic(args.json, summary)
        print(f"wrote {args.json}")
    if args.plots:
        written = plots.plot_recall_curves(summary["recall"], args.plots, args.name)
        print("wrote " + ", ".join(str(p) for p in written))


def _evaluate_frames(args, size: tuple[int, int]) -> int:
    """``evaluate`` on a single-view split (ScanNetv1): PlaneRecTR's protocol (``jobs.evaluate_frames``)."""
    from seqplanes import jobs
    from seqplanes.eval import tables

    if args.pairs is not None:
        raise InputError(f"--dataset {args.dataset} is single-view: limit the frames with --frames N, not --pairs")
    if args.colmap:
        raise InputError(f"--colmap is a two-view peer; --dataset {args.dataset} is single-view")
    summary = jobs.evaluate_frames(
        args.dataset, args.root, args.split, max_frames=args.frames, weights=args.weights,
        input_size=parse_size(args.input_size) if args.input_size else size, theta=args.theta, oracle=args.oracle,
        device=args.device, config={"size": list(size)}, progress=progress_factory(args.quiet))
    predictor_name = summary["config"]["predictor"]
    print(tables.format_tables(summary, args.name))
    print(f"\n{summary['frames']} frames; {predictor_name}: {summary['timing']['predictor_s_per_frame']:.3f} s "
          "per frame")
    _write_evaluation(args, summary)
    return 0


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt, so every ``finally`` and atomic-write cleanup runs."""


@contextlib.contextmanager
def _signals_raise(received: list[int]):
    """SIGINT and SIGTERM raise (KeyboardInterrupt / :class:`Terminated`) and are recorded in ``received``: a library
    that turns the exception into its own (open3d's import gives an ImportError) cannot hide the interruption."""

    def handler(signum, frame):
        received.append(signum)
        raise KeyboardInterrupt if signum == signal.SIGINT else Terminated()  # a second Ctrl-C still stops a cleanup

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    for signum, default in ((signal.SIGINT, signal.default_int_handler), (signal.SIGTERM, signal.SIG_DFL)):
        if signal.getsignal(signum) is default:  # an ignored signal (nohup, a caller's handler) stays as it was
            previous[signum] = signal.signal(signum, handler)
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


def _arg_names(parser: argparse.ArgumentParser, command: str) -> dict[str, str]:
    """``{dest: how the user wrote it}`` (``--max-frames``, ``INPUT``) for the messages of one sub-command."""
    names = {}
    for action in parser._subparsers._group_actions[0].choices[command]._actions:  # argparse keeps them here
        names[action.dest] = max(action.option_strings, key=len) if action.option_strings else action.dest.upper()
    return names


def _check_arguments(args) -> None:
    """Checks every argument of every sub-command gets: no empty value (``""`` would mean the current folder), no
    non-finite number, no path that is a symlink loop."""
    from seqplanes.io.paths import is_symlink_loop, resolve

    for dest, value in vars(args).items():
        name = args.arg_names.get(dest)
        if name is None:
            continue
        if isinstance(value, str) and not value.strip():
            raise InputError(f"{name} is empty; give a value (an empty path is not the current folder)")
        if isinstance(value, float) and not math.isfinite(value):
            raise InputError(f"{name} must be a finite number, got {value}")
        if isinstance(value, str) and is_symlink_loop(value):
            resolve(value, f"{name} path")


def _save_traceback(argv, error: BaseException) -> Path | None:
    """The traceback of an unexpected error, with the command line, in a new file of the temp folder."""
    import platform
    import tempfile
    import time
    import traceback

    import seqplanes

    try:
        fd, path = tempfile.mkstemp(prefix=f"seqplanes-error-{time.strftime('%Y%m%d-%H%M%S')}-", suffix=".txt")
        with os.fdopen(fd, "w") as f:
            f.write(f"seqplanes {seqplanes.__version__}, Python {platform.python_version()}, {platform.platform()}\n")
            f.write(f"command: seqplanes {' '.join(argv)}\n\n")
            f.write("".join(traceback.format_exception(error)))
        return Path(path)
    except OSError:
        return None


def _fail(args, argv: list[str], error: BaseException, received: list[int]) -> int:
    """The exit code and the one line for an error that ended a command (see the module docstring)."""
    import traceback

    prefix = f"seqplanes {args.command}"
    end_progress_lines()  # the line below starts a line of its own, not the rest of a bar's
    if received or isinstance(error, KeyboardInterrupt | Terminated):
        sigterm = (received[0] if received else None) == signal.SIGTERM or isinstance(error, Terminated)
        print("terminated" if sigterm else "interrupted", file=sys.stderr)
        return 143 if sigterm else 130
    if isinstance(error, InputError):
        if args.debug:
            traceback.print_exception(error)
        print(f"{prefix}: error: {flag_message(str(error))}", file=sys.stderr)
        return 2
    if isinstance(error, MemoryError):
        print(f"{prefix}: error: out of memory; try a smaller --size or fewer frames", file=sys.stderr)
        return 2
    if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
        print(f"{prefix}: error: {error.strerror} writing {error.filename or 'an output'}; free space or write "
              "elsewhere", file=sys.stderr)
        return 2
    if args.debug or not isinstance(error, Exception):
        raise error
    saved = _save_traceback(argv, error)
    what = f"{type(error).__name__}: {str(error).splitlines()[0][:200] if str(error) else ''}".rstrip(": ")
    where = f"the traceback is in {saved}" if saved else "rerun with --debug for the traceback"
    print(f"{prefix}: internal error ({what}); this is a bug, please report it ({where}; --debug shows it)",
          file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    """Run one command: exit 0 on success, 2 for bad input (one line on stderr), 1 for a bug (one line and the path
    of the saved traceback), 130 on Ctrl-C, 143 on SIGTERM; nothing partial is left behind in any of these."""
    # Before torch loads OpenMP: spinning OpenMP threads steal the cores from each other on a shared machine
    # (training steps measured 10x slower at load 4 on 2 cores than with passive waiting). OMP_WAIT_POLICY=ACTIVE
    # in the environment restores spinning.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from seqplanes.allocator import keep_freed_memory
    keep_freed_memory()  # numpy arrays freed and made again many times a second are not faulted in each time
    from seqplanes.io.atomic import remove_created_dirs_on_error

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: --help (0), or a usage error it printed, e.g. a --mode not in its choices (2)
        return e.code if isinstance(e.code, int) else 2
    args.arg_names = _arg_names(parser, args.command)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s",
                        handlers=[LineSafeHandler()])
    received: list[int] = []
    with _signals_raise(received):
        try:
            with remove_created_dirs_on_error():  # a run that fails leaves no empty output folder of ours
                _check_arguments(args)
                return int(args.func(args) or 0)
        except BaseException as e:  # noqa: BLE001 - the one place every error of every command is turned into a line
            if isinstance(e, SystemExit):
                raise
            return _fail(args, argv, e, received)


if __name__ == "__main__":
    sys.exit(main())
