"""Synthetic pairs rendered ahead of training into shards on disk: shard ``s`` of a store holds pairs
``s * S .. (s + 1) * S - 1`` of one deterministic pair dataset, so any process can (re)make any shard.

A store is a folder: ``store.json`` (format, shard size, the dataset's spec) and ``shard_XXXXXX.npz`` files, each
written atomically. A shard keeps what a pair sample is built from (images, depth, plane-id maps, poses, plane
parameters), not the samples: :meth:`Shard.sample` builds them with the on-the-fly dataset's ``frame_sample``, so
a pair read from a shard equals the pair the dataset gives for that index.

A run reads the store as a stream of chunks ``c = 0, 1, ...`` (chunk ``c`` is shard ``c mod num_shards``).
:func:`produce` (a training run starts it in a process of its own) writes the chunks' shards in order, at most
``ahead`` chunks beyond the furthest chunk a consumer has reached, and deletes shards a few chunks behind it.
Consumers report the chunk they are on in ``progress.<run>.<consumer>`` files and, for a missing shard, wait only
while a live producer (fresh ``producer.<run>.json``) has yet to write it; otherwise they render it themselves, so
neither side can wait on the other for ever.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from seqplanes.errors import InputError
from seqplanes.geometry import relative_pose
from seqplanes.io.atomic import atomic_path, write_json_atomic
from seqplanes.samples import frame_sample, pair_sample
from seqplanes.synth.dataset import SynthPairDataset
from seqplanes.synth.render import Shutter

FORMAT = "seqplanes.pair_shards/1"
STORE_FILE = "store.json"
HEARTBEAT_FRESH_S = 60.0  # a producer whose status file is older than this is taken for dead


def dataset_spec(dataset: SynthPairDataset) -> dict:
    """Everything that decides the pairs of a synthetic pair dataset (a store made for one spec serves no other)."""
    return {"seed": dataset.seed, "size": [dataset.width, dataset.height], "mode": dataset.mode,
            "video_fraction": dataset.video_fraction, "max_offset": dataset.max_offset,
            "pairs_per_room": dataset.views_per_room, "fov_range": list(dataset.fov_range),
            "photometric": dataset.photometric, "probe_width": dataset.targets.probe_width,
            "style": dataset.style, "assets": dataset.assets, **_shutter_spec(dataset.shutter),
            **({"near_views": dataset.targets.near_views} if dataset.targets.near_views else {})}


def _shutter_spec(shutter: Shutter) -> dict:
    """The shutter's entry of a spec: none for the default single ray, so stores made before it still match."""
    return {} if shutter.is_default else {"shutter": dataclasses.asdict(shutter)}


def dataset_from_spec(spec: dict, length: int) -> SynthPairDataset:
    return SynthPairDataset(seed=spec["seed"], length=length, size=tuple(spec["size"]), mode=spec["mode"],
                            video_fraction=spec["video_fraction"], max_offset=spec["max_offset"],
                            pairs_per_room=spec["pairs_per_room"], fov_range=tuple(spec["fov_range"]),
                            photometric=spec["photometric"], probe_width=spec["probe_width"],
                            style=spec.get("style", "procedural"), assets=spec.get("assets"),
                            shutter=Shutter(**spec["shutter"]) if "shutter" in spec else None,
                            near_views=spec.get("near_views", 0.0))


@dataclass
class Shard:
    """The arrays of one shard: frame ``2 j + v`` is view ``v`` (0 = a, 1 = b) of the shard's pair ``j``."""

    index: np.ndarray  # [S] dataset index of each pair
    overlap: np.ndarray  # [S]
    image: np.ndarray  # [2S, H, W, 3] uint8
    depth: np.ndarray  # [2S, H, W] float32 metres, 0 = no hit
    plane_ids: np.ndarray  # [2S, H, W] global plane id, 0 = non-plane
    K: np.ndarray  # [2S, 3, 3] float64
    world_from_cam: np.ndarray  # [2S, 4, 4] float64
    plane_count: np.ndarray  # [2S] visible planes of each frame
    plane_gid: np.ndarray  # [sum] their global ids, frame after frame
    plane_params: np.ndarray  # [sum, 3] float64 p = n / d in the frame's camera

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def _frame(self, f: int, max_planes: int, min_area: int | None) -> dict:
        start = int(self.plane_count[:f].sum())
        stop = start + int(self.plane_count[f])
        params = {int(g): p for g, p in zip(self.plane_gid[start:stop], self.plane_params[start:stop])}
        return frame_sample(self.image[f], self.K[f], self.depth[f], self.plane_ids[f], self.world_from_cam[f],
                            params, max_planes, min_area)

    def sample(self, j: int, max_planes: int, min_area: int | None = None) -> dict:
        """Pair sample ``j`` of the shard (architecture.md), as ``SynthPairDataset.__getitem__`` builds it."""
        a = self._frame(2 * j, max_planes, min_area)
        b = self._frame(2 * j + 1, max_planes, min_area)
        return pair_sample(a, b, float(self.overlap[j]),
                           relative_pose(self.world_from_cam[2 * j], self.world_from_cam[2 * j + 1]))


class ShardStore:
    """A folder of shards of ``SynthPairDataset(**spec)``, ``shard_size`` pairs each (see the module docstring).

    Opening a folder that already holds a store checks that it was made for the same spec and shard size.
    """

    def __init__(self, root: str | os.PathLike, spec: dict, shard_size: int, num_pairs: int):
        if shard_size < 1:
            raise InputError(f"shard size must be >= 1, got {shard_size}")
        self.root = Path(root)
        self.spec, self.shard_size = dict(spec), int(shard_size)
        self.num_shards = max(1, -(-int(num_pairs) // self.shard_size))
        info = {"format": FORMAT, "shard_size": self.shard_size, "dataset": self.spec}
        path = self.root / STORE_FILE
        if path.is_file():
            have = json.loads(path.read_text())
            if have != info:
                raise InputError(f"{self.root} holds shards of other data ({have}); this run needs {info}: "
                                 "pass another `shards` folder")
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            write_json_atomic(path, info)
        self._dataset = None

    @classmethod
    def for_dataset(cls, root, dataset: SynthPairDataset, shard_size: int) -> ShardStore:
        store = cls(root, dataset_spec(dataset), shard_size, len(dataset))
        store._dataset = dataset
        return store

    @property
    def dataset(self) -> SynthPairDataset:
        if self._dataset is None:
            self._dataset = dataset_from_spec(self.spec, self.num_shards * self.shard_size)
        return self._dataset

    def path(self, s: int) -> Path:
        return self.root / f"shard_{s:06d}.npz"

    def exists(self, s: int) -> bool:
        return self.path(s).is_file()

    def write(self, s: int, tick: Callable[[], None] = lambda: None) -> Path:
        """Render shard ``s`` and write it atomically (a concurrent writer of the same shard writes the same bytes);
        ``tick()`` is called after each pair."""
        if not 0 <= s < self.num_shards:
            raise IndexError(f"shard {s} out of range for a store of {self.num_shards} shards")
        frames, index, overlap = [], [], []
        for i in range(s * self.shard_size, (s + 1) * self.shard_size):
            fa, fb, ov = self.dataset.render(i % len(self.dataset))
            frames += [fa, fb]
            index.append(i)
            overlap.append(ov)
            tick()
        ids = np.stack([f.plane_ids for f in frames])
        arrays = {
            "index": np.asarray(index, np.int64), "overlap": np.asarray(overlap, np.float64),
            "image": np.stack([f.image for f in frames]), "depth": np.stack([f.depth for f in frames]),
            "plane_ids": ids.astype(np.uint16 if ids.max(initial=0) < 2**16 else np.int64),
            "K": np.stack([np.asarray(f.K, np.float64) for f in frames]),
            "world_from_cam": np.stack([np.asarray(f.world_from_cam, np.float64) for f in frames]),
            "plane_count": np.asarray([len(f.ids) for f in frames], np.int64),
            "plane_gid": np.concatenate([np.asarray(f.ids, np.int64) for f in frames]),
            "plane_params": np.concatenate([np.asarray(f.params, np.float64).reshape(-1, 3) for f in frames]),
        }
        with atomic_path(self.path(s), "shard") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        return self.path(s)

    def read(self, s: int) -> Shard:
        with np.load(self.path(s)) as z:
            return Shard(**{k: z[k] for k in Shard.__dataclass_fields__})

    # --- the producer / consumer protocol (see the module docstring) ---------------------------------------

    def _progress(self, run: str, consumer: str) -> Path:
        return self.root / f"progress.{run}.{consumer}"

    def _status(self, run: str) -> Path:
        return self.root / f"producer.{run}.json"

    def report(self, run: str, consumer: str, chunk: int) -> None:
        """Consumer ``consumer`` of run ``run`` is on ``chunk``."""
        write_json_atomic(self._progress(run, consumer), {"chunk": int(chunk)})

    def furthest(self, run: str) -> int | None:
        """The furthest chunk any consumer of ``run`` has reported (None before the first report)."""
        out = None
        for path in self.root.glob(f"progress.{run}.*"):
            try:
                c = int(json.loads(path.read_text())["chunk"])
            except (OSError, ValueError, KeyError):
                continue  # being replaced this instant
            out = c if out is None else max(out, c)
        return out

    def reset(self, run: str) -> None:
        """Forget ``run``'s earlier progress and producer (a resumed run starts its stream again)."""
        for path in [*self.root.glob(f"progress.{run}.*"), self._status(run)]:
            path.unlink(missing_ok=True)

    def producer_next(self, run: str) -> int | None:
        """The next chunk ``run``'s producer will write, or None without a live producer."""
        path = self._status(run)
        try:
            if time.time() - path.stat().st_mtime > HEARTBEAT_FRESH_S:
                return None
            return int(json.loads(path.read_text())["next"])
        except (OSError, ValueError, KeyError):
            return None

    def load_chunk(self, chunk: int, run: str, consumer: str, poll_s: float = 0.05) -> Shard:
        """The shard of ``chunk`` for a consumer of ``run``: reports the chunk, waits while the live producer has
        yet to write it, and renders it here when no producer will."""
        self.report(run, consumer, chunk)
        s = chunk % self.num_shards
        while not self.exists(s):
            nxt = self.producer_next(run)
            if nxt is None or chunk < nxt:  # no producer, or it passed this chunk (deleted it or skipped it)
                self.write(s)
                break
            time.sleep(poll_s)
        return self.read(s)


def produce(store: ShardStore, run: str, first: int, last: int, ahead: int = 2, keep: bool = False,
            should_stop: Callable[[], bool] = lambda: False, poll_s: float = 0.05) -> None:
    """Write the shards of chunks ``first .. last`` in order, each once the furthest consumer of ``run`` is less
    than ``ahead`` chunks behind it; delete (unless ``keep``) the shards of chunks two behind the furthest consumer
    that no chunk still ahead uses. Returns after ``last`` is written or when ``should_stop()``, removing its status
    file so that no consumer waits for it any longer."""
    n = store.num_shards
    written: list[int] = []  # chunks written or found, oldest first, whose shard is still on disk
    last_beat = [0.0, None]

    def beat(nxt: int, every_s: float = 1.0) -> None:  # the status file doubles as the heartbeat
        if nxt != last_beat[1] or time.time() - last_beat[0] > every_s:
            write_json_atomic(store._status(run), {"next": nxt, "pid": os.getpid()})
            last_beat[:] = [time.time(), nxt]

    def tidy(furthest: int) -> None:
        while written and written[0] <= furthest - 2:
            c = written.pop(0)
            if not keep and all(d % n != c % n for d in written):
                store.path(c % n).unlink(missing_ok=True)

    c = first
    beat(c)
    try:
        while c <= last:
            far = store.furthest(run)
            far = first - 1 if far is None else far
            tidy(far)
            if should_stop():
                return
            c = max(c, far - 1)  # chunks every consumer has passed are not worth making
            if c > far + ahead:
                beat(c)
                time.sleep(poll_s)
                continue
            if not store.exists(c % n):
                store.write(c % n, tick=lambda c=c: beat(c))
            written.append(c)
            c += 1
            beat(c)
    finally:  # gone: consumers stop waiting for it
        store._status(run).unlink(missing_ok=True)
