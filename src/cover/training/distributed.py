"""Data parallelism over the verifier head: process-group setup from torchrun's environment, gradient averaging.

Gradients are averaged explicitly once per optimizer step instead of through DistributedDataParallel's hooks:
GradCache runs several forwards per step (one no-grad pass, then one re-forward per micro-batch) and the loss
owns the logit scale, which DDP's once-per-forward reducer does not model. The arithmetic is DDP's: a mean over
ranks, so with the all-gathered loss (`cover.loss`) every rank holds the full-batch gradient.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass

import torch
import torch.distributed as dist

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class World:
    """This process's place in the job."""

    rank: int = 0  # global rank
    size: int = 1  # number of processes
    local_rank: int = 0  # rank on this machine (selects the GPU)
    owns_group: bool = False  # True when `setup` created the process group (and `teardown` destroys it)

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup(device: str = "auto") -> World:
    """Join the torchrun job described by RANK / WORLD_SIZE / LOCAL_RANK, or run as a single process.

    An already initialised group (e.g. a test's) is used as it is. gloo on CPU, nccl with CUDA.
    """
    if dist.is_available() and dist.is_initialized():
        return World(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)), False)
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return World()
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed support")
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if use_cuda:
        torch.cuda.set_device(local_rank)
    dist.init_process_group("nccl" if use_cuda else "gloo")
    world = World(dist.get_rank(), dist.get_world_size(), local_rank, True)
    log.info("joined process group: rank %d of %d (%s)", world.rank, world.size, dist.get_backend())
    return world


def teardown(world: World) -> None:
    if world.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def barrier(world: World) -> None:
    if world.size > 1:
        dist.barrier()


def broadcast_parameters(params: Iterable[torch.Tensor], world: World) -> None:
    """Copy rank 0's values into every rank, so all replicas start identical whatever their init."""
    if world.size > 1:
        for p in params:
            dist.broadcast(p.data, src=0)


def average_gradients(params: Iterable[torch.nn.Parameter], world: World) -> None:
    """Mean of every parameter's .grad over ranks, in one flat all-reduce (missing grads count as zero)."""
    if world.size == 1:
        return
    params = [p for p in params if p.requires_grad]
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    dist.all_reduce(flat)
    flat /= world.size
    offset = 0
    for p in params:
        n = p.grad.numel()
        p.grad.copy_(flat[offset : offset + n].view_as(p.grad))
        offset += n


def all_mean(value: float, world: World, device: torch.device | str = "cpu") -> float:
    """Mean of a Python number over ranks (for logged metrics)."""
    if world.size == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t.item() / world.size)
