"""Where training samples come from (``DataSpec``: synthetic rooms from a seed range, sequence folders or a public
dataset, stored in ``run.json``) and the dataset and collate function built from it."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from torch.utils.data import Dataset

from seqplanes import validate
from seqplanes.errors import InputError
from seqplanes.model.weights import FALLBACK_INPUT_SIZE
from seqplanes.train.config import PAIR_MODES, SOURCES, PairMode, Source


@dataclass(frozen=True)
class DataSpec:
    """Where training samples come from: on-the-fly synthetic scenes from a seed range, or sequence folders."""

    source: Source = "synth"  # "synth", "folder" or "dataset" (a public split read by seqplanes.datasets)
    synth_seed: int = 0  # first scene seed; samples use seeds synth_seed .. synth_seed + num - 1
    num: int = 100_000  # number of synthetic samples in the seed range
    size: tuple[int, int] = FALLBACK_INPUT_SIZE  # W, H of the training tensors
    mode: PairMode = "sparse"  # synthetic pair sampling mode: sparse, video or mix
    data: str | None = None  # folder of sequence folders (source "folder") or the dataset root (source "dataset")
    dataset: str | None = None  # scannetv2 | mp3d | scannetv1 (source "dataset")
    split: str = "train"  # split of the public dataset
    style: str = "procedural"  # synthetic rooms: procedural or catalogue ("auto" is resolved here, see synth.furnish)
    assets: str | None = None  # folder of the Sweet Home 3D catalogue (default: synth.assets' search)
    video_fraction: float | None = None  # mode "mix": fraction of rooms whose pairs are video pairs
    max_offset: int | None = None  # video pairs: frames 0 and d, d in 1..max_offset (default 5 in mix, else 1)
    reuse: int = 1  # synthetic pairs: > 1 renders them into shards ahead of the steps and uses each this often
    shards: str | None = None  # shard store folder (default <run>/shards when reuse > 1); set: shards at any reuse
    shard_size: int = 32  # pairs per shard (small: the first one is rendered while the run waits)
    keep_shards: bool = False  # keep used shards (a store shared by several runs); default: delete behind the run
    shutter_samples: int = 1  # synthetic frames: rays per pixel over the exposure (anti-aliasing; synth.render.Shutter)
    motion_blur_px: float = 0.0  # synthetic frames: half of them blurred by a camera turn of up to this many pixels
    near_views: float = 0.0  # synthetic paths: share that start close to a table, desk or shelf top, looking down

    def __post_init__(self):
        object.__setattr__(self, "size", tuple(int(v) for v in self.size))
        if self.source == "synth":
            from seqplanes.synth.furnish import STYLES, resolve_style

            if self.style not in STYLES:
                raise InputError(f"`style` must be one of {', '.join(STYLES)}, got {self.style!r}")
            try:  # recorded resolved in run.json, so a resumed run keeps its kind of rooms
                object.__setattr__(self, "style", resolve_style(self.style, self.assets)[0])
            except FileNotFoundError as e:
                raise InputError(f"{e}; run `make assets` or give `assets` DIR") from None
        if self.source not in SOURCES:
            raise InputError(f"data source must be 'synth', 'folder' or 'dataset', got {self.source!r}")
        if self.source == "folder" and not self.data:
            raise InputError("`data` DIR is needed for sequence-folder training")
        if self.source == "dataset" and not (self.dataset and self.data):
            raise InputError("`dataset` NAME needs `data` DIR (the dataset's folder); see docs/datasets.md")
        W, H = self.size
        if W % 32 or H % 32:
            raise InputError(f"`size` {W}x{H}: width and height must be multiples of 32 (e.g. 256x192, 128x96)")
        validate.integer(self.num, "`num`", low=1)
        validate.integer(self.synth_seed, "`synth_seed`", low=0)
        validate.image_size(W, H, "`size`")
        if self.mode not in PAIR_MODES:
            raise InputError(f"`mode` must be sparse, video or mix, got {self.mode!r}")
        if (self.mode == "mix") != (self.video_fraction is not None):
            raise InputError("`video_fraction` F is needed with `mode` mix, and only there")
        if self.video_fraction is not None and not 0.0 <= self.video_fraction <= 1.0:
            raise InputError(f"`video_fraction` must be in [0, 1], got {self.video_fraction}")
        if self.max_offset is not None and self.max_offset < 1:
            raise InputError(f"`max_offset` must be >= 1, got {self.max_offset}")
        if self.reuse < 1 or self.shard_size < 1:
            raise InputError(f"`reuse` and `shard_size` must be >= 1, got {self.reuse} and {self.shard_size}")
        if self.uses_shards and self.source != "synth":
            raise InputError("`reuse` / `shards` apply to synthetic pairs only")
        validate.integer(self.shutter_samples, "`shutter_samples`", low=1)
        if self.motion_blur_px < 0 or (self.motion_blur_px > 0 and self.shutter_samples < 2):
            raise InputError(f"`motion_blur_px` {self.motion_blur_px}: must be >= 0, and > 0 needs "
                             "`shutter_samples` >= 2 (the instants the blur is sampled at; 4 is a good choice)")
        if not 0.0 <= self.near_views <= 1.0:
            raise InputError(f"`near_views` must be a share in [0, 1], got {self.near_views}")

    @property
    def uses_shards(self) -> bool:
        return self.reuse > 1 or self.shards is not None

    @property
    def shutter(self):
        """The synthetic camera's ``synth.render.Shutter``."""
        from seqplanes.synth.render import Shutter

        return Shutter(self.shutter_samples, float(self.motion_blur_px))

    @property
    def video_max_offset(self) -> int:
        return self.max_offset if self.max_offset is not None else (5 if self.mode == "mix" else 1)


def build_dataset(spec: DataSpec, phase: str, max_planes: int = 19, run_dir: str | os.PathLike = ".",
                  rank: int = 0) -> tuple[Dataset, Callable]:
    """``(dataset, collate)`` of frames (phase ``mono``) or pairs (phase ``pair``) for ``spec``.

    ``max_planes`` (largest first) should leave one query for the non-plane instance: ``num_queries - 1``, so
    every target can be matched. Synthetic pairs with shards (``spec.uses_shards``) come from a
    ``train.data.ShardedPairs`` over ``spec.shards`` (default ``run_dir/shards``), read as consumer ``rank``.
    """
    from seqplanes import samples
    from seqplanes.synth import dataset as ds

    if spec.source == "dataset":
        from seqplanes.datasets import training_dataset

        return training_dataset(spec.dataset, spec.data, spec.split, phase, spec.size, max_planes=max_planes)
    if spec.source == "synth":
        if phase == "mono" and spec.uses_shards:
            raise InputError("`reuse` / `shards` apply to pair training (`phase` pair) only")
        if phase == "mono":
            # independent random views (several per room) for single-view training
            return (ds.SynthFrameDataset(spec.synth_seed, spec.num, spec.size, mode="random", max_planes=max_planes,
                                         style=spec.style, assets=spec.assets, shutter=spec.shutter,
                                         near_views=spec.near_views),
                    samples.collate_frames)
        pairs = ds.SynthPairDataset(spec.synth_seed, spec.num, spec.size, mode=spec.mode, max_planes=max_planes,
                                    style=spec.style, assets=spec.assets, video_fraction=spec.video_fraction,
                                    max_offset=spec.video_max_offset, shutter=spec.shutter,
                                    near_views=spec.near_views)
        if not spec.uses_shards:
            return pairs, samples.collate_pairs
        from seqplanes.synth.shards import ShardStore
        from seqplanes.train.data import ShardedPairs, run_token

        store = ShardStore.for_dataset(spec.shards or Path(run_dir) / "shards", pairs, spec.shard_size)
        return ShardedPairs(store, spec.reuse, max_planes, seed=spec.synth_seed, run=run_token(run_dir),
                            consumer=str(rank), keep=spec.keep_shards), samples.collate_pairs
    try:
        folder = ds.SequenceFolderDataset(spec.data, pairs=phase == "pair", size=spec.size, max_planes=max_planes)
    except FileNotFoundError as e:
        raise InputError(f"`data` {spec.data}: {e}; pass a sequence folder or a folder of them") from e
    return folder, samples.collate_pairs if phase == "pair" else samples.collate_frames
