"""The training data stream: a deterministic, resumable, sharded sequence of (index, augmentation seed) per rank
(``StepSampler``) and the per-sample augmentation applied to it (``AugmentedDataset``)."""

from __future__ import annotations

import torch
from torch.utils.data import Dataset, Sampler

from seqplanes.errors import InputError
from seqplanes.train.augment import GeometricAugment, PhotometricAugment


class StepSampler(Sampler):
    """Yields ``(dataset index, augmentation seed)`` for global steps ``start_step .. steps-1`` of one rank.

    Global position ``pos = step * batch * world + rank * batch + j`` walks an endless sequence of per-epoch
    permutations of the dataset (epoch ``e`` shuffled with seed ``(seed, e)``), so ranks see disjoint shards and a
    resumed run continues exactly where the checkpoint was taken. With ``block > 1`` whole blocks of ``block``
    consecutive indices are shuffled (the synthetic datasets share one room between consecutive indices and
    cache it, so this keeps generation fast). With ``positions`` the global position itself is yielded in place of
    a dataset index (for datasets that map positions to samples themselves, like ``train.data.ShardedPairs``).
    """

    def __init__(self, size: int, batch: int, steps: int, start_step: int = 0, rank: int = 0, world: int = 1,
                 seed: int = 0, shuffle: bool = True, block: int = 1, positions: bool = False):
        if size < 1:
            raise InputError("the training set is empty; check `data` / `synth_seed` and `num`")
        self.size, self.batch, self.steps, self.start = size, batch, steps, start_step
        self.rank, self.world, self.seed, self.shuffle = rank, world, seed, shuffle
        self.block = max(1, int(block))
        self.positions = bool(positions)

    def __len__(self) -> int:
        return max(self.steps - self.start, 0) * self.batch

    def _perm(self, epoch: int) -> torch.Tensor:
        if not self.shuffle:
            return torch.arange(self.size)
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        nb = -(-self.size // self.block)
        blocks = torch.randperm(nb, generator=g)
        order = (blocks[:, None] * self.block + torch.arange(self.block)[None]).flatten()
        return order[order < self.size]

    def __iter__(self):
        epoch, perm = -1, None
        per_step = self.batch * self.world
        for step in range(self.start, self.steps):
            for j in range(self.batch):
                pos = step * per_step + self.rank * self.batch + j
                if self.positions:
                    yield pos, (self.seed * 7_919 + 1) * 1_000_000_007 + pos
                    continue
                e, i = divmod(pos, self.size)
                if e != epoch:
                    epoch, perm = e, self._perm(e)
                yield int(perm[i]), (self.seed * 7_919 + 1) * 1_000_000_007 + pos


class AugmentedDataset(Dataset):
    """Applies the phase's augmentation to samples of ``base`` with a generator seeded per sample."""

    def __init__(self, base: Dataset, phase: str, geometric: GeometricAugment | None,
                 photometric: PhotometricAugment | None):
        self.base, self.phase = base, phase
        self.geometric, self.photometric = geometric, photometric

    def __len__(self) -> int:
        return len(self.base)

    def _frame(self, frame: dict, g: torch.Generator) -> dict:
        if self.geometric is not None:
            frame = self.geometric(frame, g)
        if self.photometric is not None:
            frame = dict(frame, image=self.photometric(frame["image"], g))
        return frame

    def __getitem__(self, item):
        index, seed = item
        sample = self.base[index]
        g = torch.Generator().manual_seed(int(seed) % (2**63))
        if self.phase == "mono":
            return self._frame(sample, g)
        # pairs: photometric only, each view on its own draw; geometry (and so corr) stays as given
        out = dict(sample)
        if self.photometric is not None:
            for view in ("a", "b"):
                out[view] = dict(sample[view], image=self.photometric(sample[view]["image"], g))
        return out
