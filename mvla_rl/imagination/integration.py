"""Memory-guided imagination integration (eqs. 17-19).

    h = FFN(CrossAttn(p~, z_img, z_img))
    g = sigmoid(MLP([h, p~]))
    p_bar = g * p~ + (1 - g) * h                 ("add" for the ablation: p_bar = p~ + h)

The cognitive token passes on unchanged. The gate starts near 0.5 (weights std 1e-3),
as the memory gate does.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class MemoryGuidedIntegration(nn.Module):
    """``forward(p [B, N, d], z_img [B, K, N_q, d]) -> p_bar [B, N, d]``."""

    def __init__(self, width: int, heads: int, mode: str = "mem_guided"):
        super().__init__()
        if mode not in ("mem_guided", "add"):
            raise ValueError(f"unknown integration {mode!r}: use 'mem_guided' or 'add'")
        self.mode = mode
        self.norm_q = nn.LayerNorm(width)
        self.norm_kv = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))
        self.gate = nn.Sequential(nn.Linear(2 * width, width), nn.GELU(), nn.Linear(width, width))
        for layer in (self.gate[0], self.gate[2]):
            nn.init.normal_(layer.weight, std=1e-3)
            nn.init.zeros_(layer.bias)

    def imagined(self, p: Tensor, z_img: Tensor) -> Tensor:
        """h [B, N, d]: what the memory-augmented tokens read from the imagined future."""
        kv = self.norm_kv(z_img.flatten(1, 2))
        return self.ffn(self.attn(self.norm_q(p), kv, kv, need_weights=False)[0])

    def forward(self, p: Tensor, z_img: Tensor) -> Tensor:
        h = self.imagined(p, z_img)
        if self.mode == "add":
            return p + h
        g = torch.sigmoid(self.gate(torch.cat([h, p], -1)))
        return g * p + (1 - g) * h
