"""A small ViT that returns patch tokens, trained from scratch by default."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class PatchViT(nn.Module):
    """Image [B, 3, H, W] float in [0, 1] -> patch tokens [B, (H/P) * (W/P), width]."""

    def __init__(self, image_size: int, patch_size: int, width: int, depth: int, heads: int):
        super().__init__()
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} is not a multiple of patch_size {patch_size}")
        self.grid = image_size // patch_size
        self.patch = nn.Conv2d(3, width, patch_size, stride=patch_size)
        self.pos = nn.Parameter(torch.randn(1, self.grid * self.grid, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            width, heads, 4 * width, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.width = width

    def forward(self, images: Tensor) -> Tensor:
        x = self.patch(images * 2.0 - 1.0).flatten(2).transpose(1, 2)
        return self.norm(self.blocks(x + self.pos))
