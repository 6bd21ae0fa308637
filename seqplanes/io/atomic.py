"""Atomic outputs: write to a temporary sibling, then rename, so a failed run never leaves a partial file."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

from seqplanes.errors import InputError


def check_writable_dir(path: str | os.PathLike, what: str = "output") -> Path:
    """Create ``path``'s parent folder if needed and check it is writable; raise ``InputError`` otherwise."""
    path = Path(path)
    parent = path.parent if path.parent != Path("") else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(
            f"cannot create the folder {parent} for the {what} ({e.strerror}); choose a writable path"
        ) from e
    if not os.access(parent, os.W_OK):
        raise InputError(f"the folder {parent} for the {what} is not writable; choose a writable path")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, what: str = "output"):
    """Yield a temporary file path beside ``path``; on success it is renamed onto ``path``, on error removed."""
    path = check_writable_dir(path, what)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp creates 0600; give the result the permissions a plain open() would (umask applied)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(data)


def write_json_atomic(path: str | os.PathLike, obj, indent: int | None = 1) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=indent) + "\n").encode())


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, what: str = "output folder"):
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` (which must not hold data we
    did not write: an existing non-empty folder is an error), on error it is removed."""
    path = check_writable_dir(Path(path), what)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise InputError(f"{path} already exists and is not an empty folder; choose a new output path or remove it")
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp creates 0700
        if path.exists():
            path.rmdir()
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
