"""What imagination reads from the world model's UNet: its blocks' outputs as one function
of tensors (``UNetFeatures``), and the feature pyramid that turns them into tokens."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class UNetFeatures(nn.Module):
    """The UNet's predicted latents and its mid and up blocks' outputs (what imagination
    reads), as one function of tensors: forward hooks are Python, so a traced graph would
    not run them, but it returns what they capture while tracing."""

    def __init__(self, unet: nn.Module):
        super().__init__()
        self.unet = unet

    def forward(self, x: Tensor, tau: Tensor, context: Tensor, ids: Tensor) -> tuple[Tensor, ...]:
        captured: list[Tensor] = []

        def grab(module, args, out):
            captured.append(out if torch.is_tensor(out) else out[0])

        hooks = [blk.register_forward_hook(grab) for blk in (self.unet.mid_block, *self.unet.up_blocks)]
        try:
            sample = self.unet(x, tau, context, ids, return_dict=False)[0]
        finally:
            for h in hooks:
                h.remove()
        return (sample, *captured)


class FeaturePyramid(nn.Module):
    """FPN over coarse-to-fine features [B, K, C_s, H_s, W_s] -> tokens [B, K, N_z, d].

    1x1 lateral convs to ``width``, top-down (upsample the coarser map and add), then the
    finest map is average-pooled to a sqrt(N_z) x sqrt(N_z) grid of tokens.
    """

    def __init__(self, in_channels: list[int], width: int, tokens: int):
        super().__init__()
        side = int(tokens**0.5)
        if side * side != tokens:
            raise ValueError(f"tokens={tokens} must be a square number")
        self.side = side
        self.lateral = nn.ModuleList(nn.Conv2d(c, width, 1) for c in in_channels)
        self.smooth = nn.Conv2d(width, width, 3, padding=1)
        self.norm = nn.LayerNorm(width)

    def forward(self, features: list[Tensor]) -> Tensor:
        b, k = features[0].shape[:2]
        x = None
        for lateral, f in zip(self.lateral, features, strict=True):
            y = lateral(f.flatten(0, 1))
            x = y if x is None else y + F.interpolate(x, size=y.shape[-2:], mode="nearest")
        x = F.adaptive_avg_pool2d(self.smooth(x), self.side)
        return self.norm(x.flatten(2).transpose(1, 2)).reshape(b, k, self.side * self.side, -1)
