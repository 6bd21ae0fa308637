"""A stage's independent jobs in forked processes or threads (seqplanes/parallel.py)."""

from __future__ import annotations

import multiprocessing
import os
import signal
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

from seqplanes import parallel


def test_jobs_run_in_forked_processes_unless_off():
    for workers, processes, kind in ((2, True, ProcessPoolExecutor), (2, False, ThreadPoolExecutor),
                                     (1, True, ProcessPoolExecutor), (1, False, ThreadPoolExecutor)):
        with parallel.executor(workers, processes) as pool:
            assert isinstance(pool, kind)
            pids = {pool.submit(os.getpid).result() for _ in range(4)}
            assert (os.getpid() not in pids) == (kind is ProcessPoolExecutor)


def _kind_in_daemon(queue) -> None:
    with parallel.executor(2) as pool:
        queue.put(type(pool).__name__ + ":" + str(pool.submit(sum, [1, 2]).result()))


def test_a_daemon_process_runs_its_jobs_in_threads():
    """A daemon process (a worker of the caller's own pool) may not have children: threads instead."""
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_kind_in_daemon, args=(queue,), daemon=True)
    child.start()
    child.join(30)
    assert queue.get(timeout=5) == "ThreadPoolExecutor:3"


def test_cpu_cores_counts_the_cores_this_process_may_use():
    assert 1 <= parallel.cpu_cores() <= (os.cpu_count() or 1)


def _sigint_ignored() -> bool:
    return signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def test_worker_processes_leave_ctrl_c_to_the_calling_process():
    with parallel.executor(1) as pool:
        assert pool.submit(_sigint_ignored).result()


def test_jobs_run_in_threads_where_forking_is_unsafe(monkeypatch):
    """macOS can fork, but its system libraries are not safe in a forked child: threads there."""
    monkeypatch.setattr(parallel.sys, "platform", "darwin")
    assert not parallel.can_fork()
    with parallel.executor(2) as pool:
        assert isinstance(pool, ThreadPoolExecutor)
