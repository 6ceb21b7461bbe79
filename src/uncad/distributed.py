"""Distributed helpers of the training loop.

The process group ``torchrun`` describes (``WORLD_SIZE``, ``LOCAL_RANK``; NCCL on GPU, gloo on
CPU), this process's place in it (:class:`DistInfo`) and device, sums over the ranks and barriers.
A plain single process is rank 0 of a world of 1: no process group, nothing to communicate.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from .errors import ConfigError


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the process group: ``rank`` of ``world``, and its GPU on the node (``local_rank``)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: torch.device) -> DistInfo:
    """Join the process group torchrun describes (``WORLD_SIZE`` > 1); single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistInfo(rank=dist.get_rank(), world=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", "0")))


def all_reduce_sum(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """``values`` summed over the ranks, in place (unchanged in a single process)."""
    if info.world > 1:
        import torch.distributed as dist

        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def barrier(info: DistInfo) -> None:
    """Wait for every rank (nothing to wait for in a single process)."""
    if info.world > 1:
        import torch.distributed as dist

        dist.barrier()


def pick_device(name: str, info: DistInfo) -> torch.device:
    """This rank's device for the config's ``device`` (``auto``, ``cpu`` or ``cuda``)."""
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError("device: cuda requested but no CUDA device is available")
    return torch.device("cuda", info.local_rank)


__all__ = ["DistInfo", "setup_distributed", "all_reduce_sum", "barrier", "pick_device"]
