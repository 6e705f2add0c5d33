"""Data-parallel training under ``torchrun`` (DDP; gloo on CPU, NCCL on GPUs).

``torchrun --nproc_per_node N recipes/train_imitation.py ...`` sets ``RANK`` /
``WORLD_SIZE``; every rank then trains on its own shard of episodes (episode id modulo
the world size) and DDP averages the gradients, so N ranks with batch B step like one
process with batch N*B. The loss is wrapped as a module (``ImitationLoss``, the
TorchRL ``LossModule`` pattern) because DDP synchronises gradients through a module's
``forward``.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import Tensor, nn


class ImitationLoss(nn.Module):
    """``forward(batch, state) -> (loss, final recurrent state)`` of ``policy.loss``."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, batch: TensorDictBase, state: TensorDictBase | None = None) -> tuple[Tensor, dict]:
        loss, final = self.policy.loss(batch, state)
        return loss, {"state": final}


def world() -> tuple[int, int]:
    """(rank, world size) from torchrun's environment; (0, 1) without it."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def setup(device: torch.device) -> tuple[int, int]:
    rank, size = world()
    if size > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=rank, world_size=size)
    return rank, size


def wrap(loss: nn.Module, device: torch.device, find_unused_parameters: bool = False) -> nn.Module:
    """DDP around the loss module when running with several ranks, else the module itself.
    ``find_unused_parameters``: for losses that use a part of the model only in some steps."""
    if not (dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
        return loss
    ids = [device.index or 0] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(
        loss, device_ids=ids, find_unused_parameters=find_unused_parameters
    )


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
