"""DistributedDataParallel helpers: the ``torchrun`` process group, all-reduced flags, barriers and the weight
hash that checks every rank ended with the same weights."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str = "cpu") -> DistInfo:
    """Join the ``torchrun`` process group when ``WORLD_SIZE > 1`` (gloo on CPU, nccl on CUDA); else single process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def any_each(flags: tuple[bool, ...], dist_info: DistInfo) -> tuple[bool, ...]:
    """For each flag, whether it holds on any rank (one all-reduce for all of them)."""
    if dist_info.world == 1:
        return tuple(flags)
    import torch.distributed as dist

    t = torch.tensor([int(f) for f in flags], dtype=torch.int64)
    if dist.get_backend() == "nccl":
        t = t.cuda()
    dist.all_reduce(t)
    return tuple(bool(v) for v in t.tolist())


def barrier(dist_info: DistInfo) -> None:
    if dist_info.world > 1:
        import torch.distributed as dist

        dist.barrier()


def state_dict_hash(network: torch.nn.Module) -> str:
    """A SHA-256 of a network's parameters and buffers (name order), for cross-rank equality checks."""
    import hashlib

    h = hashlib.sha256()
    for name, t in sorted(network.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
