"""Data-parallel training under ``torchrun`` (DDP or FSDP; gloo on CPU, NCCL on GPUs).

``torchrun --nproc_per_node N recipes/train_imitation.py ...`` sets ``RANK`` /
``WORLD_SIZE``; every rank then trains on its own shard of episodes (episode id modulo
the world size) and the gradients are averaged, so N ranks with batch B step like one
process with batch N*B. DDP and FSDP wrap the loss module
(``training.loss.DiffusionImitationLoss``), as they act through a module's ``forward``.

``parallel="fsdp"`` shards the loss module with FSDP2 (``fully_shard``) as one unit:
parameters, gradients and optimiser state are split over the ranks (each holds 1/N of
them) and the parameters are gathered for each forward / backward, for backbones whose
optimiser state does not fit one device. ``gathered`` materialises the full parameters
on every rank (a collective) for what needs them whole, such as the EMA update.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.distributed.fsdp import FSDPModule, fully_shard
from torch.distributed.tensor import DTensor

PARALLEL = ("ddp", "fsdp")


def world() -> tuple[int, int]:
    """(rank, world size) from torchrun's environment; (0, 1) without it."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def setup(device: torch.device) -> tuple[int, int]:
    rank, size = world()
    if size > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=rank, world_size=size)
    return rank, size


def check_parallel(parallel: str) -> None:
    if parallel not in PARALLEL:
        raise ValueError(f"unknown parallel {parallel!r}: use one of {PARALLEL}")


class _PlainOutput(nn.Module):
    """A loss module whose TensorDict output is handed on as a dict: FSDP2 finds the
    tensors to hook its gradient reduction on through pytree, which a TensorDict hides."""

    def __init__(self, loss: nn.Module):
        super().__init__()
        self.loss = loss

    def forward(self, *args, **kwargs) -> dict:
        return dict(self.loss(*args, **kwargs).items())


def wrap(
    loss: nn.Module, device: torch.device, find_unused_parameters: bool = False, parallel: str = "ddp"
) -> nn.Module:
    """DDP around the loss module, or FSDP2 sharding of it in place (``parallel="fsdp"``),
    when running with several ranks; else the module itself. Make the optimiser after
    this call: FSDP replaces the parameters by their shards (DTensors).
    ``find_unused_parameters``: DDP, for losses that use a part of the model only in some steps."""
    check_parallel(parallel)
    if not (dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
        return loss
    if parallel == "fsdp":
        if device.type == "cuda":  # FSDP's device mesh takes the current device
            torch.cuda.set_device(device)
        return fully_shard(_PlainOutput(loss))
    ids = [device.index or 0] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(
        loss, device_ids=ids, find_unused_parameters=find_unused_parameters
    )


@contextmanager
def gathered(module: nn.Module) -> Iterator[None]:
    """The full parameters of an FSDP-sharded ``module`` on every rank inside the block
    (all ranks must enter it); a no-op for any other module."""
    if not isinstance(module, FSDPModule):
        yield
        return
    module.unshard()
    try:
        yield
    finally:
        module.reshard()


def full_value(x: Tensor) -> Tensor:
    """A DTensor's full value (a collective), any other tensor as it is."""
    return x.full_tensor() if isinstance(x, DTensor) else x


def shard(episode: Tensor, rank: int, size: int) -> Tensor:
    """Frame indices of this rank's episodes (episode id % size == rank)."""
    if size == 1:
        return torch.arange(episode.shape[0])
    keep = torch.nonzero(episode % size == rank).squeeze(-1)
    if keep.numel() == 0:
        raise ValueError(f"rank {rank} of {size} has no episodes: use fewer ranks or more demos")
    return keep


def cleanup() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
