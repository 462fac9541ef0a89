"""The process group of a training run: one process, or several under ``torchrun`` (NCCL on GPUs, gloo on CPUs).

Every collective here is entered by all ranks at the same point of the training loop, so none can leave the
others waiting: a decision one rank takes (a non-finite loss) is first reduced over all ranks, and work that
only one rank needs (validation, checkpoints) is either shared between the ranks or done without a collective.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from ..core.devices import device_from_name

__all__ = ["Distributed"]


@dataclass
class Distributed:
    """Rank, world size and device of this process, and the collectives the trainer needs.

    Create it with :meth:`setup`; :meth:`close` destroys the process group if :meth:`setup` created it.
    """

    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def setup(cls, device_name: str) -> Distributed:
        """Join the process group that ``torchrun`` describes in the environment (WORLD_SIZE > 1), or run alone."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls(0, 1, device_from_name(device_name))
        use_cuda = torch.cuda.is_available() and device_name in ("auto", "cuda")
        owns = not dist.is_initialized()
        if owns:
            dist.init_process_group("nccl" if use_cuda else "gloo")
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if use_cuda:
            torch.cuda.set_device(local)
            device = torch.device("cuda", local)
        else:
            device = torch.device("cpu")
        return cls(dist.get_rank(), dist.get_world_size(), device, owns)

    def all_true(self, flag: bool) -> bool:
        """True on every rank iff ``flag`` is true on every rank (one small all-reduce)."""
        if self.world == 1:
            return flag
        t = torch.tensor([1 if flag else 0], device=self.device, dtype=torch.int32)
        dist.all_reduce(t, op=dist.ReduceOp.MIN)
        return bool(t.item())

    def gather(self, obj) -> list:
        """Every rank's ``obj``, in rank order, on every rank (picklable objects)."""
        if self.world == 1:
            return [obj]
        out: list = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def broadcast(self, obj):
        """Rank 0's ``obj`` on every rank (picklable objects)."""
        if self.world == 1:
            return obj
        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def close(self) -> None:
        if self.owns_group and dist.is_initialized():
            dist.destroy_process_group()
            self.owns_group = False
