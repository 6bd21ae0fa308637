"""Atomic outputs: write to a temporary sibling, then rename, so a failed run never leaves a partial file.

Temporaries are named ``.NAME.pPID-HOST.XXXXXXXX.tmp[.EXT]`` (the writer's process id and a tag of its host), so a
later run into the same folder can tell a temporary of ours that a killed process left (its process is gone) from
one being written right now, and removes only the former.

A group of outputs (a reconstruction's scene.glb, scene.json, recording, preview: :func:`atomic_group`) is committed
as one transaction: its renames happen while the writer holds an exclusive lock (``flock``) of every output folder,
so two runs writing the same group never interleave; the run that commits last wins whole, and a writer waits at
most :data:`LOCK_WAIT_S` for another's commit before it fails with an ``InputError``.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import fcntl
import json
import logging
import os
import re
import shutil
import socket
import tempfile
import time
import zlib
from collections.abc import Mapping
from pathlib import Path

from seqplanes.errors import InputError

log = logging.getLogger("seqplanes")

# folders created by check_writable_dir inside remove_created_dirs_on_error(), to remove again on failure
_CREATED: contextvars.ContextVar[list[Path] | None] = contextvars.ContextVar("seqplanes_created_dirs", default=None)
_HOST = f"{zlib.crc32(socket.gethostname().encode()):08x}"[:6]
# how long a writer waits for another run's commit into the same folder (a commit is renames only: milliseconds)
LOCK_WAIT_S = 60.0
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.p(?P<pid>[0-9]+)-(?P<host>[0-9a-f]{6})\.[a-z0-9_]{8}\.tmp(?P<ext>\.[^.]*)?$")


def check_writable_dir(path: str | os.PathLike, what: str = "output") -> Path:
    """Create ``path``'s parent folder if needed and check it is writable; raise ``InputError`` otherwise.

    Inside :func:`remove_created_dirs_on_error` the folders created here are removed again (when still empty) if
    the run fails, so a run that stops before writing leaves no empty output folder behind."""
    path = Path(path)
    parent = path.parent if path.parent != Path("") else Path(".")
    missing = []
    p = parent
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(
            f"cannot create the folder {parent} for the {what} ({e.strerror}); choose a writable path"
        ) from e
    created = _CREATED.get()
    if created is not None:
        created.extend(reversed(missing))  # outermost first
    if not os.access(parent, os.W_OK):
        raise InputError(f"the folder {parent} for the {what} is not writable; choose a writable path")
    return path


@contextlib.contextmanager
def remove_created_dirs_on_error():
    """Folders that :func:`check_writable_dir` creates in this block are removed (if empty) when the block raises."""
    token = _CREATED.set([])
    try:
        yield
    except BaseException:
        for d in reversed(_CREATED.get()):
            with contextlib.suppress(OSError):
                d.rmdir()  # only an empty folder goes; anything with content stays
        raise
    finally:
        _CREATED.reset(token)


def _temporary_prefix(name: str) -> str:
    return f".{name}.p{os.getpid()}-{_HOST}."


def _process_alive(pid: int) -> bool:
    if pid <= 0:
        return True  # not a process id we wrote: leave the file alone
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # another user's live process (or an id the OS cannot hold): keep the file
    return True


def remove_stale_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Remove the temporaries of ours in ``folder`` whose writer process on this host is gone (a killed run's
    leftovers); returns what was removed. Files of other names, other hosts or live processes are never touched."""
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = _TEMPORARY.match(entry.name)
        if not m or m["host"] != _HOST or _process_alive(int(m["pid"])):
            continue
        ext = m["ext"] or ""
        if ext and not m["name"].lower().endswith(ext.lower()):
            continue  # our files keep the target's suffix: .scene.glb.p1-abcdef.XXXXXXXX.tmp.glb
        path = Path(entry.path)
        with contextlib.suppress(OSError):
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(path)
            else:
                path.unlink()
            removed.append(path)
    return removed


def _temporary(path: Path, what: str) -> Path:
    """A new empty temporary file beside ``path`` (checked to be a writable file location), named as ours."""
    path = check_writable_dir(path, what)
    if path.is_dir():
        raise InputError(f"the {what} {path} is a folder; give a file name")
    if path.exists() and not path.is_file():  # the rename below would replace a device or pipe (even /dev/null)
        raise InputError(f"the {what} {path} is a device or a pipe, not a file; give a file path")
    remove_stale_temporaries(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=_temporary_prefix(path.name), suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def _commit(tmp: Path, path: Path) -> None:
    """Rename the finished temporary ``tmp`` onto ``path``."""
    # mkstemp creates 0600; give the result the permissions a plain open() would (umask applied)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, what: str = "output"):
    """Yield a temporary file path beside ``path``; on success it is renamed onto ``path``, on error removed."""
    tmp = _temporary(Path(path), what)
    try:
        yield tmp
        _commit(tmp, Path(path))
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _lock_folder(folder: str) -> int | None:
    """An open descriptor of ``folder`` holding its exclusive ``flock`` (None where the file system has no locks),
    waited for at most :data:`LOCK_WAIT_S`; closing the descriptor releases the lock."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    deadline = time.monotonic() + LOCK_WAIT_S
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return fd
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise InputError(f"another run has been writing its outputs into {folder} for over "
                                     f"{LOCK_WAIT_S:.0f} s (it holds the folder's lock); wait until it ends or "
                                     "write elsewhere") from None
                time.sleep(0.02)
            except OSError as e:
                if e.errno not in (errno.ENOLCK, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EINVAL):
                    raise
                log.debug("no file locks in %s (%s): its outputs are committed unlocked", folder, e.strerror)
                os.close(fd)
                return None
    except BaseException:
        os.close(fd)
        raise


@contextlib.contextmanager
def folder_locks(folders):
    """Hold the exclusive lock of every folder in ``folders`` (taken in one order, so two writers cannot deadlock)."""
    fds = []
    try:
        for folder in sorted({os.path.realpath(f) for f in folders}):
            fds.append(_lock_folder(folder))
        yield
    finally:
        for fd in fds:
            if fd is not None:
                os.close(fd)


@contextlib.contextmanager
def atomic_group(paths: Mapping[str, str | os.PathLike], labels: Mapping[str, str] | None = None):
    """Yield ``{key: temporary path}`` beside each of ``paths`` (``{key: path}``, ``labels[key]`` naming it in error
    messages); when the block succeeds, every temporary is renamed onto its path under :func:`folder_locks` of the
    output folders (one transaction: a concurrent run's group is committed wholly before or after this one); when it
    fails, every temporary is removed and no output changes."""
    labels = labels or {}
    targets = {key: Path(p) for key, p in paths.items()}
    temporaries: dict[str, Path] = {}
    try:
        for key, path in targets.items():
            temporaries[key] = _temporary(path, labels.get(key, "output"))
        yield dict(temporaries)
        with folder_locks(path.parent for path in targets.values()):
            for key, path in targets.items():
                _commit(temporaries.pop(key), path)
    finally:  # what is left was not committed: the block or the commit failed
        for tmp in temporaries.values():
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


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
    remove_stale_temporaries(path.parent)
    tmp = Path(tempfile.mkdtemp(prefix=_temporary_prefix(path.name), suffix=".tmp", dir=path.parent))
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
