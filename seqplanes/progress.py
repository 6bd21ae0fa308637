"""The progress callable library loops accept, ``progress(iterable, desc=, total=)``, and its do-nothing default.

Only ``cli.py`` makes progress bars (tqdm, ``cli.progress_factory``); library code takes a :class:`Progress`.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol, TypeVar

T = TypeVar("T")


class Progress(Protocol):
    """Wraps an iterable to report its progress; returns something that yields the same items."""

    def __call__(self, iterable: Iterable[T], desc: str = "", total: int | None = None) -> Iterable[T]: ...


def no_progress(iterable: Iterable[T], desc: str = "", total: int | None = None) -> Iterable[T]:
    """The default :class:`Progress`: the iterable itself, no report."""
    return iterable
