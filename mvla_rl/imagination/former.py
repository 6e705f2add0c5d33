"""The imagination former (eqs. 14-16): compress K imagined steps of latent tokens.

    z_bar = z + e_time                               (learnable temporal embedding)
    q_hat_k = SpatAttn(q_k, z_bar_k, z_bar_k)        (learnable queries, per imagined step)
    z_img = FFN(TempAttn(q_hat_1..K))                (across the K steps, per query)

Residual connections and pre-LayerNorms around each attention and the FFN are our
choice (the paper gives the operators only); they keep the block trainable from scratch.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class ImaginationFormer(nn.Module):
    """``forward(z [B, K, N_z, d]) -> z_img [B, K, N_q, d]``."""

    def __init__(self, horizon: int, queries: int, width: int, heads: int):
        super().__init__()
        self.horizon = horizon
        self.time = nn.Parameter(torch.randn(horizon, 1, width) * 0.02)
        self.queries = nn.Parameter(torch.randn(horizon, queries, width) * 0.02)
        self.norm_tokens = nn.LayerNorm(width)
        self.spatial = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm_temporal = nn.LayerNorm(width)
        self.temporal = nn.MultiheadAttention(width, heads, batch_first=True)
        self.ffn = nn.Sequential(
            nn.LayerNorm(width), nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width)
        )

    def forward(self, z: Tensor) -> Tensor:
        b, k, n, d = z.shape
        if k != self.horizon:
            raise ValueError(f"expected {self.horizon} imagined steps, got {k}")
        tokens = self.norm_tokens(z + self.time).reshape(b * k, n, d)
        q = self.queries.expand(b, -1, -1, -1).reshape(b * k, -1, d)
        q = q + self.spatial(q, tokens, tokens, need_weights=False)[0]
        nq = q.shape[1]
        steps = q.reshape(b, k, nq, d).transpose(1, 2).reshape(b * nq, k, d)  # a sequence over K per query
        h = self.norm_temporal(steps)
        steps = steps + self.temporal(h, h, h, need_weights=False)[0]
        steps = steps + self.ffn(steps)
        return steps.reshape(b, nq, k, d).transpose(1, 2)
