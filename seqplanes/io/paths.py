"""Paths a user gives us, checked once before any work: inputs resolved (symlink loops and empty names refused),
and every output checked against every input and every other output, so no run overwrites what it reads or
writes two results onto one file.
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Mapping
from pathlib import Path

from seqplanes.errors import InputError


def resolve(path: str | os.PathLike, what: str) -> Path:
    """The absolute path with every symlink followed; ``InputError`` for an empty name, a symlink loop or a name
    too long. A path that does not exist resolves too (its existing part is followed)."""
    text = os.fspath(path)
    if not str(text).strip():
        raise InputError(f"the {what} is an empty path; give a file or folder name (an empty name is not the "
                         "current folder)")
    try:
        os.stat(text)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError(f"the {what} {text} is a symlink loop (links that lead back to themselves); give a real "
                             "path or fix the links") from None
        if e.errno == errno.ENAMETOOLONG:
            raise InputError(f"the {what} path is too long for the file system ({len(str(text))} characters)") from None
        # missing files or a file where a folder is expected are reported by the reader / writer, with context
    except ValueError:  # an embedded NUL byte
        raise InputError(f"the {what} {text!r} is not a valid path (it holds a NUL character)") from None
    return Path(os.path.realpath(text))


def _same_file(a: Path, b: Path) -> bool:
    """Resolved ``a`` and ``b`` are one file: equal paths, or hard links of one inode."""
    if a == b:
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _inside(path: Path, folder: Path) -> bool:
    return path != folder and path.is_relative_to(folder)


def check_outputs(outputs: Mapping[str, str | os.PathLike], inputs: Mapping[str, str | os.PathLike] = (),
                  *, folder_outputs: tuple[str, ...] = ()) -> dict[str, Path]:
    """Check the outputs of one run against its inputs and each other, before anything is read or written.

    ``outputs`` and ``inputs`` map a description (used in messages, e.g. ``"--rrd recording"``) to a path; outputs
    named in ``folder_outputs`` are folders (the run fills them), the others files. Refused, with ``InputError``:
    an empty or looping path; a file output that is an existing folder, device or pipe (or a folder output that is a
    file); an output that is an input file or lies inside an input folder; a folder output that contains an input;
    two outputs that resolve to one file (one would silently replace the other). Returns the outputs as given.
    """
    outs = {what: (Path(p), resolve(p, what)) for what, p in outputs.items()}
    ins = {what: (Path(p), resolve(p, what)) for what, p in dict(inputs).items()}
    for what, (given, real) in outs.items():
        if what in folder_outputs:
            if real.exists() and not real.is_dir():
                raise InputError(f"the {what} {given} is a file; give a folder name")
        elif real.is_dir():
            raise InputError(f"the {what} {given} is a folder; give a file name")
        elif real.exists() and not real.is_file():
            # writing goes through a temporary and a rename, which would replace a device or pipe (as root, even
            # /dev/null) with a plain file
            raise InputError(f"the {what} {given} is a device or a pipe, not a file; give a file path (to drop an "
                             "output, leave its option out)")
        for in_what, (in_given, in_real) in ins.items():
            if _same_file(real, in_real):
                raise InputError(f"the {what} {given} is the {in_what} {in_given}: writing it would destroy the "
                                 "input; write outputs elsewhere")
            if in_real.is_dir() and _inside(real, in_real):
                raise InputError(f"the {what} {given} is inside the {in_what} {in_given}; write outputs elsewhere so "
                                 "the input stays untouched")
            if what in folder_outputs and _inside(in_real, real):
                raise InputError(f"the {what} {given} contains the {in_what} {in_given}; choose an output folder "
                                 "that holds none of the inputs")
    items = list(outs.items())
    for i, (what, (given, real)) in enumerate(items):
        for other, (other_given, other_real) in items[i + 1:]:
            if _same_file(real, other_real):
                raise InputError(f"the {what} {given} and the {other} {other_given} are the same file; one would "
                                 "replace the other: give each output its own path")
            for (wa, ga, ra), (wb, gb, rb) in (((what, given, real), (other, other_given, other_real)),
                                               ((other, other_given, other_real), (what, given, real))):
                if wb in folder_outputs and _inside(ra, rb):
                    raise InputError(f"the {wa} {ga} is inside the {wb} {gb}; give outputs that do not nest")
    return {what: given for what, (given, _) in outs.items()}


def file_name_with_suffix(path: str | os.PathLike, suffix: str, what: str, note: str = "") -> Path:
    """``path`` must name a file ending in ``suffix`` (e.g. ``.glb``) with a name before it (``out/.glb`` has none)."""
    path = Path(path)
    example = f"{path.parent / ('scene' + suffix)}{note}"
    if path.name.lower() == suffix:
        raise InputError(f"the {what} {path} has no file name before {suffix}; e.g. {example}")
    if path.suffix.lower() != suffix:
        raise InputError(f"the {what} {path} must end in {suffix}; e.g. {example}")
    return path


def is_symlink_loop(path: str | os.PathLike) -> bool:
    """Whether following ``path`` runs into a symlink loop (``ELOOP``)."""
    try:
        os.stat(path)
    except OSError as e:
        return e.errno == errno.ELOOP
    except ValueError:
        return False
    return False


def refuse_special_file(path: str | os.PathLike, what: str) -> None:
    """``InputError`` if ``path`` exists but is no regular file or folder (a FIFO or a device: reading one blocks
    or never ends); a missing path is left to the reader's own message."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        raise InputError(f"the {what} {path} is not a regular file (a pipe or a device); give a file")


def read_input_text(path: str | os.PathLike, what: str, hint: str) -> str:
    """The text of an input file a user named (``what``: e.g. "pose file"); ``InputError`` naming the file and
    ``hint`` (what to give instead) when it is missing, a folder, a device or pipe, or unreadable."""
    path = Path(path)
    refuse_special_file(path, what)
    try:
        return path.read_text()
    except FileNotFoundError:
        raise InputError(f"{what} {path} does not exist; {hint}") from None
    except IsADirectoryError:
        raise InputError(f"{what} {path} is a folder; {hint}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"cannot read {what} {path} ({e}); {hint}") from None
