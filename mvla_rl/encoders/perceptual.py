"""The perceptual branch: SE-bottleneck channel compression of the raw visual tokens.

1x1 conv C -> hidden, ReLU, squeeze-excite (pool, hidden -> hidden/r -> hidden,
sigmoid, rescale), 1x1 conv hidden -> d_p. The token count stays; channels shrink.
The tokens are layer-normalised at the end (our choice; the paper is silent): unscaled,
they come out ~0.05 per channel, too small for memory retrieval and the expert's
perception attention to pass on or learn from.
"""

from __future__ import annotations

from torch import Tensor, nn


class SEBottleneck(nn.Module):
    def __init__(self, in_channels: int, hidden: int, reduction: int, out_channels: int):
        super().__init__()
        self.reduce = nn.Sequential(nn.Conv2d(in_channels, hidden, 1), nn.ReLU())
        self.excite = nn.Sequential(
            nn.AdaptiveAvgPool2d(1),
            nn.Conv2d(hidden, max(hidden // reduction, 1), 1),
            nn.ReLU(),
            nn.Conv2d(max(hidden // reduction, 1), hidden, 1),
            nn.Sigmoid(),
        )
        self.expand = nn.Conv2d(hidden, out_channels, 1)
        self.norm = nn.LayerNorm(out_channels)

    def forward(self, tokens: Tensor, grid: int) -> Tensor:
        """tokens [B, grid*grid, C] -> [B, grid*grid, out_channels]."""
        b, n, c = tokens.shape
        x = tokens.transpose(1, 2).reshape(b, c, grid, grid)
        x = self.reduce(x)
        x = self.expand(x * self.excite(x))
        return self.norm(x.flatten(2).transpose(1, 2))
