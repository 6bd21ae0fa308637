"""The ``seqplanes`` command: argument parsing, logging, threads and progress bars live here and nowhere else.

Each sub-command is a ``_cmd_<name>(args)`` function; library code is imported lazily so ``--help`` is fast.
A :class:`seqplanes.errors.InputError` becomes a one-line message on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Iterable

from seqplanes.errors import InputError

log = logging.getLogger("seqplanes")


def progress_factory(quiet: bool):
    """A ``progress(iterable, desc=..., total=...)`` wrapper for library code: tqdm, or a pass-through."""

    def progress(iterable: Iterable, desc: str = "", total: int | None = None):
        if quiet:
            return iterable
        from tqdm import tqdm

        return tqdm(iterable, desc=desc, total=total, leave=False, dynamic_ncols=True, file=sys.stderr)

    return progress


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> ``(W, H)``, both positive."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"size {text!r} is not WxH (e.g. 256x192)") from None
    if w <= 0 or h <= 0:
        raise InputError(f"size {text!r} must have a positive width and height (e.g. 256x192)")
    return w, h


def set_threads(n: int | None) -> None:
    import torch

    if n:
        torch.set_num_threads(n)


# --------------------------------------------------------------------------------------------------
# sub-commands (each owns its parser section and its handler)
# --------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="seqplanes", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_synth, _add_train, _add_bench):
        add(sub)
    return parser


def _add_synth(sub) -> None:
    p = sub.add_parser("synth", help="generate synthetic planar indoor sequences with exact ground truth")
    p.set_defaults(func=_cmd_synth)


def _cmd_synth(args) -> int:
    raise InputError("seqplanes synth is not available yet")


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
    p.add_argument("--preset", choices=("tiny", "cpu", "paper"), default="cpu", help="model preset (default cpu)")
    p.add_argument("--init", metavar="WEIGHTS", help="start from these weights (e.g. phase 1's weights.safetensors)")
    src = p.add_argument_group("data (synthetic by default)")
    src.add_argument("--synth-seed", type=int, default=0, help="first synthetic scene seed (default 0)")
    src.add_argument("--num", type=int, default=100_000, help="synthetic samples in the seed range (default 100000)")
    src.add_argument("--size", default="256x192", help="training resolution WxH, multiples of 32 (default 256x192)")
    src.add_argument("--mode", default="sparse", help="synthetic pair mode (default sparse)")
    src.add_argument("--data", metavar="DIR", help="train on sequence folders under DIR instead")
    opt = p.add_argument_group("optimisation")
    opt.add_argument("--steps", type=int, help="total optimizer steps (default 1000)")
    opt.add_argument("--batch", type=int, default=8, help="frames (mono) or pairs (pair) per step and rank")
    opt.add_argument("--lr", type=float, default=1e-4)
    opt.add_argument("--warmup", type=int, default=100, help="linear warm-up steps")
    opt.add_argument("--clip", type=float, default=0.01, help="gradient-norm clip (0 = off)")
    opt.add_argument("--corr-weight", type=float, default=0.0,
                     help="auxiliary correspondence loss on C from ground-truth plane ids (0 = the paper's pose-only)")
    opt.add_argument("--seed", type=int, default=0)
    run = p.add_argument_group("running")
    run.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (default 500)")
    run.add_argument("--log-every", type=int, help="steps between metrics lines (default 10)")
    run.add_argument("--max-minutes", type=float, help="stop cleanly (final checkpoint) after this many minutes")
    run.add_argument("--workers", type=int, help="DataLoader worker processes (default 0)")
    run.add_argument("--threads", type=int, help="torch CPU threads per process")
    run.add_argument("--device", default="auto", help="auto, cpu or cuda")
    run.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)


def _cmd_train(args) -> int:
    from seqplanes.train import loop
    from seqplanes.train.losses import LossConfig

    set_threads(args.threads)
    if bool(args.out) == bool(args.resume):
        raise InputError("pass either --out DIR (a new run) or --resume DIR (continue one), not both or neither")
    out = args.out or args.resume
    overrides = {"steps": args.steps, "workers": args.workers, "checkpoint_every": args.checkpoint_every,
                 "log_every": args.log_every}
    config = data = None
    if not args.resume:
        W, H = parse_size(args.size)
        data = loop.DataSpec(source="folder" if args.data else "synth", synth_seed=args.synth_seed, num=args.num,
                             size=(W, H), mode=args.mode, data=args.data)
        config = loop.TrainConfig.for_phase(
            args.phase, batch=args.batch, lr=args.lr, warmup_steps=args.warmup, clip_norm=args.clip, seed=args.seed,
            loss=LossConfig(w_corr=args.corr_weight), **{k: v for k, v in overrides.items() if v is not None},
        )
    summary = loop.run(out, preset=args.preset, init=args.init, data=data, config=config, resume=bool(args.resume),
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
    p.add_argument("--presets", default="paper,cpu", help="comma-separated presets: paper, cpu, tiny")
    p.add_argument("--sizes", default="256x192,640x480", help="comma-separated input sizes WxH (multiples of 32)")
    p.add_argument("--json", metavar="FILE", help="also write the report as JSON")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (median)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_bench)


def _cmd_bench(args) -> int:
    from seqplanes.eval.flops import PRESETS, bench, format_table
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
    report = bench(presets, sizes, repeats=args.repeats, progress=progress_factory(args.quiet))
    report["threads"] = args.threads
    print(format_table(report))
    if args.json:
        write_json_atomic(args.json, report)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s")
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"seqplanes {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
