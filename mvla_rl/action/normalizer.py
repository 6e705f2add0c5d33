"""Action normalisation to [-1, 1] from dataset statistics (1st / 99th percentiles)."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class ActionNormalizer(nn.Module):
    """``normalize(a)`` maps [q01, q99] to [-1, 1] (clipped); ``unnormalize`` inverts it.

    The bounds are buffers, so they travel with the checkpoint.
    """

    def __init__(self, action_dim: int):
        super().__init__()
        self.register_buffer("low", -torch.ones(action_dim))
        self.register_buffer("high", torch.ones(action_dim))

    @torch.no_grad()
    def fit(self, actions: Tensor) -> ActionNormalizer:
        """Fit bounds from actions [..., A]; a constant dimension gets a unit range."""
        flat = actions.reshape(-1, actions.shape[-1]).float()
        if not torch.isfinite(flat).all():
            raise ValueError("cannot fit action statistics: actions contain non-finite values")
        low, high = torch.quantile(flat, 0.01, dim=0), torch.quantile(flat, 0.99, dim=0)
        flat_dims = (high - low) < 1e-6
        self.low.copy_(torch.where(flat_dims, low - 1.0, low))
        self.high.copy_(torch.where(flat_dims, high + 1.0, high))
        return self

    def normalize(self, actions: Tensor) -> Tensor:
        return (2 * (actions - self.low) / (self.high - self.low) - 1).clamp(-1, 1)

    def unnormalize(self, actions: Tensor) -> Tensor:
        return (actions.clamp(-1, 1) + 1) / 2 * (self.high - self.low) + self.low
