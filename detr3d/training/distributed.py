"""Multi-process training with PyTorch's own engine: `torchrun` starts the processes, this module joins
them into a process group (gloo on CPU, nccl with CUDA) and answers the few questions training asks.

    torchrun --standalone --nproc-per-node 2 -m detr3d train --batch-size 1 --steps 2000

Every rank runs the same `detr3d.training.loop.train`; with a process group initialised it wraps the model in
DistributedDataParallel, gives each rank a disjoint block of every step's samples, reduces the loss
normaliser over ranks (as the original DETR3D's ``reduce_mean`` of the box count) and lets only rank 0
write checkpoints and logs. Stopping (time budget, callback) is agreed on by all ranks, so none is left
waiting in a collective.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = [
    "DistContext",
    "all_reduce_max",
    "all_reduce_mean",
    "context",
    "init_from_env",
    "shutdown",
    "world_size_from_env",
]


@dataclass(frozen=True)
class DistContext:
    """This process's place in the job: ``rank`` of ``world_size`` (1 and 0 without a process group)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Whether this process writes checkpoints, logs and progress bars."""
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}: expected an integer, got {value!r}") from None


def world_size_from_env() -> int:
    """WORLD_SIZE as `torchrun` sets it (1 when unset)."""
    return _env_int("WORLD_SIZE", 1)


def shutdown() -> None:
    """Leave the process group, if one is initialised."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def init_from_env(backend: str | None = None) -> DistContext:
    """Join the process group `torchrun` describes in the environment (RANK, WORLD_SIZE, LOCAL_RANK,
    MASTER_ADDR/PORT); a no-op returning the single-process context when WORLD_SIZE is unset or 1.
    ``backend`` defaults to nccl when CUDA is available, else gloo."""
    world_size = world_size_from_env()
    if world_size < 1:
        raise ValueError(f"environment variable WORLD_SIZE: expected >= 1, got {world_size}")
    if world_size == 1:
        return DistContext()
    rank, local_rank = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    if not 0 <= rank < world_size:
        raise ValueError(f"environment variable RANK: expected 0 <= RANK < {world_size}, got {rank}")
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this PyTorch build has no torch.distributed")
    if not dist.is_initialized():
        backend = backend or ("nccl" if torch.cuda.is_available() else "gloo")
        if backend == "nccl":
            torch.cuda.set_device(local_rank)
        dist.init_process_group(backend=backend)
    return context()


def context() -> DistContext:
    """The current process group's context (single-process when none is initialised)."""
    if not (dist.is_available() and dist.is_initialized()):
        return DistContext()
    return DistContext(dist.get_rank(), dist.get_world_size(), _env_int("LOCAL_RANK", 0))


def _collective_device() -> torch.device:
    """Where the backend's collectives run: nccl needs CUDA tensors, gloo takes CPU ones."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_reduce_mean(value: torch.Tensor) -> torch.Tensor:
    """The mean of ``value`` over ranks (``value`` itself without a process group); a constant for autograd."""
    if not context().enabled:
        return value
    reduced = value.detach().to(_collective_device(), copy=True)
    dist.all_reduce(reduced, op=dist.ReduceOp.SUM)
    return (reduced / dist.get_world_size()).to(value.device)


def all_reduce_max(value: bool | float) -> float:
    """The maximum of a per-rank number over ranks: how all ranks agree on "stop" or "bad step"."""
    if not context().enabled:
        return float(value)
    t = torch.tensor([float(value)], dtype=torch.float64, device=_collective_device())
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return float(t.item())
