"""The paper's frame augmentation (appendix "Data Augmentation"), on uint8 frames.

In a fixed order: random resized crop of 90% of the area (aspect 1.0) back to the input
size, brightness (+-0.2), contrast and saturation (x[0.8, 1.2]), hue (+-0.05). Built on
kornia's batched augmentations; off at evaluation (the policy never calls it).

``per="frame"`` (the default, the paper's "per-frame") draws the parameters for every
frame on its own; ``per="clip"`` draws one set per training row and applies it to all
the row's frames, as a camera that stays put between frames. On the suite's 32 px
frames and a from-scratch encoder, MemoryVLA trained with either does not learn to recall
ShellGameTouch's cue, and without augmentation it does (docs/findings.md): so it is off
by default (``enabled=True`` is the paper's recipe, for larger models and real images).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import kornia.augmentation as K
import torch
from kornia.augmentation.container.params import ParamItem
from torch import Tensor, nn


@dataclass
class AugmentConfig:
    enabled: bool = False  # frame augmentation of the training images (the paper's; off: docs/findings.md)
    crop_area: float = 0.9  # random resized crop of this fraction of the area
    brightness: float = 0.2  # colour jitter: brightness
    contrast: float = 0.2  # colour jitter: contrast
    saturation: float = 0.2  # colour jitter: saturation
    hue: float = 0.05  # colour jitter: hue
    per: Literal["frame", "clip"] = "frame"  # one draw per frame, or per training row


class FrameAugmentation(nn.Module):
    """uint8 [B, T, 3k, H, W] (rows of T frames, k stacked per frame) -> uint8 of the same
    shape. ``per="clip"``: one draw per row b for all its T x k frames; ``"frame"``: one
    per 3-channel frame."""

    def __init__(self, cfg: AugmentConfig, image_size: int):
        super().__init__()
        if cfg.per not in ("clip", "frame"):
            raise ValueError(f"unknown augmentation per={cfg.per!r}: use 'clip' or 'frame'")
        self.enabled = cfg.enabled
        self.per = cfg.per
        self.ops = K.AugmentationSequential(
            K.RandomResizedCrop((image_size, image_size), scale=(cfg.crop_area, cfg.crop_area), ratio=(1, 1)),
            K.RandomBrightness((1 - cfg.brightness, 1 + cfg.brightness)),
            K.RandomContrast((1 - cfg.contrast, 1 + cfg.contrast)),
            K.RandomSaturation((1 - cfg.saturation, 1 + cfg.saturation)),
            K.RandomHue((-cfg.hue, cfg.hue)),
        )

    @torch.no_grad()
    def forward(self, images: Tensor) -> Tensor:
        if not self.enabled:
            return images
        if images.dtype != torch.uint8 or images.shape[-3] % 3:
            raise ValueError(
                f"expected uint8 RGB frames [..., 3k, H, W], got {images.dtype} {tuple(images.shape)}"
            )
        shape = images.shape
        x = images.reshape(-1, 3, *shape[-2:]).float() / 255.0
        params = None
        if self.per == "clip":
            rows = shape[0] if images.ndim > 3 else 1
            drawn = self.ops.forward_parameters(torch.Size([rows, *x.shape[1:]]))
            params = self._repeat(drawn, rows, x.shape)
        out = self.ops(x, params=params)
        return (out.clamp(0, 1) * 255).round().to(torch.uint8).reshape(shape)

    @staticmethod
    def _repeat(params: list[ParamItem], rows: int, shape: torch.Size) -> list[ParamItem]:
        """Per-row parameters [rows, ...] -> per-frame [rows * frames, ...], row-major."""
        each = shape[0] // rows

        def expand(key: str, value: Tensor) -> Tensor:
            if key == "forward_input_shape":
                return torch.tensor(shape)
            return value.repeat_interleave(each, 0)

        return [ParamItem(p.name, {k: expand(k, v) for k, v in p.data.items()}) for p in params]
