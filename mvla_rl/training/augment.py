"""The paper's per-frame augmentation (appendix "Data Augmentation"), on uint8 frames.

In a fixed order: random resized crop of 90% of the area (aspect 1.0) back to the input
size, brightness (+-0.2), contrast and saturation (x[0.8, 1.2]), hue (+-0.05). Built on
kornia's batched augmentations; off at evaluation (the policy never calls it).
"""

from __future__ import annotations

from dataclasses import dataclass

import kornia.augmentation as K
import torch
from torch import Tensor, nn


@dataclass
class AugmentConfig:
    enabled: bool = True
    crop_area: float = 0.9
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05


class FrameAugmentation(nn.Module):
    """uint8 [..., 3k, H, W] -> uint8 of the same shape; each 3-channel frame on its own."""

    def __init__(self, cfg: AugmentConfig, image_size: int):
        super().__init__()
        self.enabled = cfg.enabled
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
        return (self.ops(x).clamp(0, 1) * 255).round().to(torch.uint8).reshape(shape)
