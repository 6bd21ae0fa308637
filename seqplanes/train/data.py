"""Training data made ahead of the step: synthetic pairs read from a shard store (``seqplanes.synth.shards``) that
a producer process fills, each shard used ``reuse`` times (a fresh order and fresh augmentation each time).

The stream is a function of the global sample position only (chunk ``c = pos // (S * reuse)``, then a per-use
permutation of the shard seeded by ``(seed, c, use)``), so a resumed run and every DDP rank read exactly what an
uninterrupted single stream would; the producer only decides when a shard is rendered, never what it holds.
"""

from __future__ import annotations

import hashlib
import logging
import multiprocessing
import os
from dataclasses import dataclass

import torch
from torch.utils.data import Dataset, get_worker_info

from seqplanes.synth.shards import ShardStore, produce

log = logging.getLogger("seqplanes.train")


class ShardedPairs(Dataset):
    """Pair samples of a :class:`ShardStore` by global sample position (the sampler passes positions).

    ``len`` is one pass: every shard ``reuse`` times; positions beyond it start the next pass (chunks go on
    counting, so later passes draw new orders).
    """

    positional = True  # StepSampler(positions=True): items are global positions, not dataset indices

    def __init__(self, store: ShardStore, reuse: int, max_planes: int, min_area: int | None = None, seed: int = 0,
                 run: str = "run", consumer: str = "0", keep: bool = False):
        if reuse < 1:
            raise ValueError(f"reuse must be >= 1, got {reuse}")
        self.store, self.reuse, self.max_planes, self.min_area = store, int(reuse), int(max_planes), min_area
        self.seed, self.run, self.consumer = int(seed), run, consumer
        self.keep = bool(keep)  # the producer keeps used shards (a store shared by several runs)
        self._cache: dict[int, object] = {}

    @property
    def chunk_size(self) -> int:
        return self.store.shard_size * self.reuse

    def __len__(self) -> int:
        return self.store.num_shards * self.chunk_size

    def locate(self, pos: int) -> tuple[int, int]:
        """``(chunk, pair index within its shard)`` of global sample position ``pos``."""
        S = self.store.shard_size
        chunk, within = divmod(int(pos), self.chunk_size)
        use, slot = divmod(within, S)
        g = torch.Generator().manual_seed((self.seed * 1_000_003 + chunk) * 64 + use)
        return chunk, int(torch.randperm(S, generator=g)[slot])

    def _consumer(self) -> str:
        info = get_worker_info()
        return f"{self.consumer}.{info.id if info is not None else 'main'}"

    def __getitem__(self, pos: int) -> dict:
        chunk, j = self.locate(pos)
        shard = self._cache.get(chunk)
        if shard is None:
            shard = self.store.load_chunk(chunk, self.run, self._consumer())
            self._cache = {c: v for c, v in self._cache.items() if c > chunk - 2}  # positions only move forward
            self._cache[chunk] = shard
        return shard.sample(j, self.max_planes, self.min_area)


def run_token(run_dir: str | os.PathLike) -> str:
    """The same short name on every rank for a run folder (names its progress and producer files)."""
    return hashlib.sha1(str(os.path.abspath(run_dir)).encode()).hexdigest()[:12]


@dataclass
class Producer:
    """A producer process filling a store for one run (:func:`start_producer`); ``stop()`` ends it."""

    process: multiprocessing.Process
    stop_event: object

    def stop(self, timeout_s: float = 30.0) -> None:
        self.stop_event.set()
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5.0)


def _producer_main(root: str, spec: dict, shard_size: int, num_pairs: int, run: str, first: int, last: int,
                   ahead: int, keep: bool, nice: int, stop_event, parent: int) -> None:
    torch.set_num_threads(1)
    if nice:
        os.nice(nice)
    store = ShardStore(root, spec, shard_size, num_pairs)
    # a trainer killed outright (SIGKILL) cannot set the event: the producer then sees itself orphaned and ends
    produce(store, run, first, last, ahead=ahead, keep=keep,
            should_stop=lambda: stop_event.is_set() or os.getppid() != parent)


def start_producer(data: ShardedPairs, first_pos: int, last_pos: int, *, ahead: int = 2, nice: int = 5) -> Producer:
    """Start a process that renders the shards of positions ``first_pos .. last_pos`` ahead of the consumers.

    It runs at ``nice`` (default +5): the training ranks, which wait on each other every step, keep the cores,
    and the producer takes what they leave (it makes ``1 / reuse`` of the data the steps use).
    """
    store = data.store
    store.reset(data.run)
    first, last = data.locate(first_pos)[0], data.locate(last_pos)[0]
    ctx = multiprocessing.get_context("spawn")
    stop_event = ctx.Event()
    proc = ctx.Process(
        target=_producer_main, daemon=True, name="seqplanes-shard-producer",
        args=(str(store.root), store.spec, store.shard_size, store.num_shards * store.shard_size, data.run, first,
              last, ahead, data.keep, nice, stop_event, os.getpid()),
    )
    proc.start()
    log.info("shard producer %d: chunks %d..%d into %s (reuse %d)", proc.pid, first, last, store.root, data.reuse)
    return Producer(proc, stop_event)
