"""Readers of the public plane benchmarks (ScanNetv2 and Matterport3D two-view, ScanNetv1 single-view) that yield
the same samples as the synthetic datasets; docs/datasets.md says where to get them and how to lay them out.
"""

from __future__ import annotations

import os

from seqplanes.errors import InputError

#: dataset name -> (kind of sample, its splits)
DATASETS = {
    "scannetv2": ("pair", ("train", "test")),
    "mp3d": ("pair", ("train", "val", "test")),
    "scannetv1": ("frame", ("train", "val", "test")),
}


def build_dataset(name: str, root: str | os.PathLike, split: str, *, frames: bool = False, **options):
    """The torch ``Dataset`` of ``name`` (``scannetv2`` | ``mp3d`` | ``scannetv1``) under ``root``.

    Pair datasets yield pair samples (``a`` = the papers' reference view), ``scannetv1`` frame samples, both
    exactly the synthetic datasets' type (docs/architecture.md). With ``frames=True`` a pair dataset yields its
    single views instead (item ``2 i`` / ``2 i + 1`` = view a / b of pair ``i``), for monocular training.
    ``options`` go to the reader: ``size=(w, h)``, ``max_planes``, ``min_area``, and ``mask_source`` (pair
    datasets) or ``depth_key`` (scannetv1).
    """
    if name not in DATASETS:
        raise InputError(f"unknown dataset {name!r}; choose one of {', '.join(DATASETS)}")
    if not os.path.isdir(root):
        raise InputError(f"dataset root {root} is not a folder; pass `root` DIR with the {name} data")
    if name == "scannetv2":
        from seqplanes.datasets.scannetv2 import ScanNetV2Pairs

        pairs = ScanNetV2Pairs(root, split, **options)
    elif name == "mp3d":
        from seqplanes.datasets.mp3d import MP3DPairs

        pairs = MP3DPairs(root, split, **options)
    else:
        from seqplanes.datasets.scannetv1 import ScanNetV1Frames

        return ScanNetV1Frames(root, split, **options)
    if frames:
        from seqplanes.datasets.samples import PairViews

        return PairViews(pairs)
    return pairs


def sample_kind(name: str) -> str:
    """``"pair"`` or ``"frame"``: what ``build_dataset(name, ...)`` yields."""
    if name not in DATASETS:
        raise InputError(f"unknown dataset {name!r}; choose one of {', '.join(DATASETS)}")
    return DATASETS[name][0]


def training_dataset(name: str, root: str | os.PathLike, split: str, phase: str, size: tuple[int, int],
                     **options):
    """``(dataset, collate)`` for ``seqplanes.train.loop.train``: frame samples for phase ``"mono"`` (a pair
    split's single views, or ScanNetv1's frames), pair samples for phase ``"pair"``, resized to ``size = (w, h)``.
    """
    from seqplanes.samples import collate_frames, collate_pairs

    if phase not in ("mono", "pair"):
        raise InputError(f"phase must be 'mono' or 'pair', got {phase!r}")
    if phase == "pair" and sample_kind(name) != "pair":
        raise InputError(f"dataset {name!r} is single-view; train phase 'pair' needs scannetv2 or mp3d")
    dataset = build_dataset(name, root, split, frames=phase == "mono", size=tuple(size), **options)
    return dataset, collate_pairs if phase == "pair" else collate_frames
