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
    for add in (_add_synth,):
        add(sub)
    return parser


def _add_synth(sub) -> None:
    p = sub.add_parser("synth", help="generate synthetic planar indoor sequences with exact ground truth")
    p.set_defaults(func=_cmd_synth)


def _cmd_synth(args) -> int:
    raise InputError("seqplanes synth is not available yet")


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
