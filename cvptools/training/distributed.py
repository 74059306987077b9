"""DistributedDataParallel plumbing: process-group setup from torchrun's environment.

``torchrun --nproc_per_node N -m cvptools.train ...`` sets ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK``; :func:`init_distributed` reads them, picks NCCL for CUDA and gloo for CPU and
gives each rank its device (``cuda:LOCAL_RANK`` on GPUs). Without those variables (or with
``WORLD_SIZE=1``) everything degrades to a single process and the collectives are no-ops.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistContext", "init_distributed", "resolve_device", "all_reduce_sum", "barrier",
           "cleanup", "broadcast_flag"]


@dataclass
class DistContext:
    """Where this process stands in a (possibly single-process) run.

    Attributes:
        rank: global rank (0 for a single process).
        world: number of processes.
        local_rank: rank on this machine (selects the GPU).
        device: this rank's device.
        enabled: True when a process group is initialised (world > 1).
        owned: True when :func:`init_distributed` created the group (and should destroy it).
    """

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    enabled: bool = False
    owned: bool = False

    @property
    def is_main(self) -> bool:
        """True on rank 0 (the rank that logs and writes checkpoints)."""
        return self.rank == 0


def resolve_device(choice: str, local_rank: int = 0) -> torch.device:
    """``"auto"`` / ``"cpu"`` / ``"cuda"`` to a device (``cuda:local_rank`` for CUDA)."""
    if choice == "auto":
        choice = "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but CUDA is not available")
        return torch.device("cuda", local_rank % max(1, torch.cuda.device_count()))
    if choice != "cpu":
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {choice!r}")
    return torch.device("cpu")


def init_distributed(device_choice: str = "auto") -> DistContext:
    """Join the process group torchrun describes (or run as one process).

    Args:
        device_choice: ``"auto"``, ``"cpu"`` or ``"cuda"``.

    Returns:
        A :class:`DistContext`.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    device = resolve_device(device_choice, local_rank)
    if world <= 1:
        return DistContext(0, 1, 0, device, False, False)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    owned = False
    if not dist.is_initialized():
        if not dist.is_available():
            raise RuntimeError("torch.distributed is not available in this build")
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend=backend, rank=rank, world_size=world)
        owned = True
    return DistContext(rank, world, local_rank, device, True, owned)


def all_reduce_sum(t: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """Sum ``t`` over ranks (in place on a copy on ``ctx.device``); identity for one process."""
    if not ctx.enabled:
        return t
    x = t.detach().to(ctx.device).clone()
    dist.all_reduce(x, op=dist.ReduceOp.SUM)
    return x.to(t.device)


def broadcast_flag(flag: bool, ctx: DistContext) -> bool:
    """True when ``flag`` is True on any rank (so all ranks take the same branch)."""
    if not ctx.enabled:
        return bool(flag)
    x = torch.tensor([1.0 if flag else 0.0], device=ctx.device)
    dist.all_reduce(x, op=dist.ReduceOp.MAX)
    return bool(x.item() > 0)


def barrier(ctx: DistContext) -> None:
    """Wait for every rank (no-op for one process)."""
    if ctx.enabled:
        if ctx.device.type == "cuda":
            dist.barrier(device_ids=[ctx.device.index])
        else:
            dist.barrier()


def cleanup(ctx: DistContext) -> None:
    """Destroy the process group if :func:`init_distributed` created it."""
    if ctx.enabled and ctx.owned and dist.is_initialized():
        dist.destroy_process_group()
