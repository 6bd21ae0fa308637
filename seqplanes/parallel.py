"""Independent jobs of one stage run at once: in forked worker processes on Linux, else in threads.

numpy releases the GIL only inside each call, so on arrays of tens of thousands of elements threads mostly wait for
one another (the multi-view stage on 2 cores: 1.1x from two threads, 1.6x from two processes); pycolmap's bundle
adjuster holds the GIL for a whole solve, its SIFT extraction for much of one. A job's inputs and result are pickled.

"fork", not "forkserver" or "spawn": those run the caller's main script again in each child, which a user's script
without a ``if __name__ == "__main__"`` guard cannot survive. The executor forks all its workers at its first job,
before its own management thread starts. The children run numpy, scipy, shapely and pycolmap only: never torch or
open3d, whose thread pools a fork does not copy.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor


def cpu_cores() -> int:
    """CPU cores this process may run on (its affinity mask; at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def can_fork() -> bool:
    """Whether jobs can run in forked processes here: on Linux (macOS can fork, but its system libraries are not safe
    to use in a forked child, which is why Python spawns there), where this process may have children (a daemon
    process, e.g. a worker of the caller's own pool, may not)."""
    return sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods() \
        and not multiprocessing.current_process().daemon


def ignore_interrupts() -> None:
    """In a worker process: Ctrl-C is the calling process's to handle (it stops the workers), not a traceback from
    each worker."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def executor(workers: int, processes: bool = True) -> Executor:
    """An executor of ``workers`` forked processes (``processes`` and :func:`can_fork`), else of ``workers`` threads."""
    if processes and can_fork():
        return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                                   initializer=ignore_interrupts)
    return ThreadPoolExecutor(max_workers=max(1, workers))
