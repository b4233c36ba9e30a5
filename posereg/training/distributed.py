"""The trainer's ranks under ``torchrun``: which process this is, the global sample indices each rank draws
per step, and the decisions every rank takes together (all-reduce MIN / MAX; the flag itself alone)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.utils.data import Sampler


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def dist_from_env() -> DistInfo:
    """torchrun sets WORLD_SIZE/RANK/LOCAL_RANK; without them (or WORLD_SIZE=1) no process group is made."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    return DistInfo(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))


class StepSampler(Sampler[list[int]]):
    """Batches of global sample indices for steps [start, end) of one rank."""

    def __init__(self, start: int, end: int, batch: int, dist_info: DistInfo):
        self.start, self.end, self.batch, self.d = start, end, batch, dist_info

    def __len__(self) -> int:
        return max(0, self.end - self.start)

    def __iter__(self) -> Iterator[list[int]]:
        for s in range(self.start, self.end):
            base = (s * self.d.world + self.d.rank) * self.batch
            yield list(range(base, base + self.batch))


def all_ranks_true(flag: bool, device: torch.device) -> bool:
    """Whether ``flag`` holds on every rank (all-reduce MIN); the flag itself without a process group."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return flag
    t = torch.tensor([1 if flag else 0], dtype=torch.int32, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return bool(t.item())


def any_rank_true(flag: bool, device: torch.device) -> bool:
    """Whether ``flag`` holds on some rank (all-reduce MAX), e.g. one rank's time limit stops them all."""
    return not all_ranks_true(not flag, device)
