"""A small ViT that returns patch tokens, trained from scratch by default."""

from __future__ import annotations

from typing import get_args

import torch
from torch import Tensor, nn

from mvla_rl.config import Stem


class ConvStem(nn.Module):
    """Image [B, 3, H, W] -> [B, width, H/P, W/P]: a 3x3 convolution at full resolution,
    max-pooled over each P x P patch, then a 1x1 projection to ``width``.

    Why: the linear patch embedding sees a small object differently at each place inside
    its patch, so two patches showing the same colour (a cue cube and its match) get
    unrelated tokens until training aligns them. Pooling local features makes the token
    say *what* is in the patch wherever it sits: a from-scratch classifier on this ViT
    learns RememberColor3's colour match from fewer layouts with it than with the linear
    embedding (``tools/diagnose_matching.py net=vit_conv`` / ``net=vit_patch``;
    docs/findings.md).
    """

    def __init__(self, patch_size: int, width: int, channels: int):
        super().__init__()
        self.local = nn.Sequential(nn.Conv2d(3, channels, 3, padding=1), nn.GELU())
        self.pool = nn.MaxPool2d(patch_size)
        self.project = nn.Conv2d(channels, width, 1)

    def forward(self, x: Tensor, film: Tensor | None = None) -> Tensor:
        """``film [B, 2 * channels]``: scale and shift of the local features before pooling."""
        return self.project(self.pool(_film(self.local(x), film)))


def _film(h: Tensor, film: Tensor | None) -> Tensor:
    """``h [B, C, H, W]`` scaled by ``1 + scale`` and shifted per channel, ``film = [scale; shift]``."""
    if film is None:
        return h
    scale, shift = film[:, :, None, None].chunk(2, 1)
    return h * (1 + scale) + shift


class PatchViT(nn.Module):
    """Image [B, 3, H, W] float in [0, 1] -> patch tokens [B, (H/P) * (W/P), width].

    ``stem``: ``patch`` (the ViT's linear patch embedding) or ``conv`` (``ConvStem`` with
    ``stem_channels`` local features). ``forward(images, film)``: ``film [B, 2 *
    film_channels]`` scales and shifts the stem's features per channel (FiLM, as RT-1
    conditions its image tower on the instruction), before the blocks mix the patches."""

    def __init__(
        self,
        image_size: int,
        patch_size: int,
        width: int,
        depth: int,
        heads: int,
        stem: Stem = "patch",
        stem_channels: int = 16,
    ):
        super().__init__()
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} is not a multiple of patch_size {patch_size}")
        self.grid = image_size // patch_size
        if stem == "patch":
            self.patch = nn.Conv2d(3, width, patch_size, stride=patch_size)
        elif stem == "conv":
            self.patch = ConvStem(patch_size, width, stem_channels)
        else:
            raise ValueError(f"unknown vision stem {stem!r}: use one of {get_args(Stem)}")
        self.film_channels = width if stem == "patch" else stem_channels
        self.pos = nn.Parameter(torch.randn(1, self.grid * self.grid, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            width, heads, 4 * width, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.width = width

    def forward(self, images: Tensor, film: Tensor | None = None) -> Tensor:
        x = images * 2.0 - 1.0
        x = self.patch(x, film) if isinstance(self.patch, ConvStem) else _film(self.patch(x), film)
        return self.norm(self.blocks(x.flatten(2).transpose(1, 2) + self.pos))
