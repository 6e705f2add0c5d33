"""The DiT denoiser (paper Sec. III-E): noisy action chunk -> predicted noise.

Tokens: [condition; actions], condition = timestep embedding + Linear(cognitive token),
actions = Linear(7 -> width) + learnable positions. Each block: pre-LN self-attention
over all tokens (cognition attention), pre-LN cross-attention from the action tokens
to the perceptual tokens (perception attention), pre-LN MLP. Final LN + Linear -> 7,
zero-initialised. Only the *output* projection of perception attention starts at zero
(the reference also zeroes its input projections, so that branch never learns).
The perceptual tokens do not change over a denoising chain, so their keys and values
are a separate step (``DiT.perceptual_kv``) that a sampler runs once per chain, not
once per denoising step.
``conditioning="adaln"`` also scales and shifts each LayerNorm's output by a projection
of the condition (DiT's adaLN, zero-initialised: it starts as the token-only network).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvla_rl.memory.retrieval import project_heads, sinusoidal

KeysValues = list[tuple[Tensor, Tensor]]  # per block: keys, values [B, heads, N, width / heads]


def _in_projections(attn: nn.MultiheadAttention) -> tuple[Tensor, Tensor, Tensor]:
    """The query, key and value weights of ``attn`` (packed when kdim == vdim == width)."""
    if attn.in_proj_weight is not None:
        return attn.in_proj_weight.chunk(3)
    return attn.q_proj_weight, attn.k_proj_weight, attn.v_proj_weight


def grid_position(grid: int, width: int) -> Tensor:
    """A fixed 2-D encoding of a ``grid`` x ``grid`` patch grid, row-major [grid^2, width]:
    the sin-cos encoding of the column in the first half of the channels, of the row in the
    second."""
    if width % 4:
        raise ValueError(f"a 2-D position encoding needs a width divisible by 4, got {width}")
    rows, cols = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
    half = width // 2
    return torch.cat([sinusoidal(cols.flatten(), half, 16.0), sinusoidal(rows.flatten(), half, 16.0)], -1)


class DiTBlock(nn.Module):
    def __init__(self, width: int, heads: int, perceptual_width: int, adaln: bool = False):
        super().__init__()
        self.ada = nn.Linear(width, 6 * width) if adaln else None  # (shift, scale) per norm
        if self.ada is not None:
            nn.init.zeros_(self.ada.weight)
            nn.init.zeros_(self.ada.bias)
        self.norm1 = nn.LayerNorm(width)
        self.cognition_attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm2 = nn.LayerNorm(width)
        self.perception_attn = nn.MultiheadAttention(
            width, heads, kdim=perceptual_width, vdim=perceptual_width, batch_first=True
        )
        nn.init.zeros_(self.perception_attn.out_proj.weight)
        nn.init.zeros_(self.perception_attn.out_proj.bias)
        self.norm3 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))

    def perceptual_kv(self, perceptual: Tensor) -> tuple[Tensor, Tensor]:
        """Perception attention's keys and values of ``perceptual [B, N, d_p]``, each
        [B, heads, N, width / heads]: ``perception_attn``'s own projections."""
        attn = self.perception_attn
        _, wk, wv = _in_projections(attn)
        _, bk, bv = attn.in_proj_bias.chunk(3)
        h = attn.num_heads
        return project_heads(perceptual, wk, bk, h), project_heads(perceptual, wv, bv, h)

    def _perceive(self, q: Tensor, kv: tuple[Tensor, Tensor]) -> Tensor:
        """``perception_attn(q, perceptual, perceptual)`` from precomputed keys and values."""
        attn = self.perception_attn
        qh = project_heads(q, _in_projections(attn)[0], attn.in_proj_bias.chunk(3)[0], attn.num_heads)
        return attn.out_proj(F.scaled_dot_product_attention(qh, *kv).transpose(1, 2).flatten(2))

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], condition: Tensor) -> Tensor:
        mods = [(0.0, 0.0)] * 3
        if self.ada is not None:
            m = self.ada(condition)[:, None].chunk(6, -1)
            mods = [(m[0], m[1]), (m[2], m[3]), (m[4], m[5])]

        def norm(layer: nn.LayerNorm, y: Tensor, i: int) -> Tensor:
            shift, scale = mods[i]
            return layer(y) * (1 + scale) + shift

        h = norm(self.norm1, x, 0)
        x = x + self.cognition_attn(h, h, h, need_weights=False)[0]
        cond, actions = x[:, :1], x[:, 1:]
        q = norm(self.norm2, actions, 1)  # [B R, T, w] -> each perceptual row's R chunks as one query set
        attended = self._perceive(q.reshape(kv[0].shape[0], -1, q.shape[-1]), kv)
        actions = actions + attended.reshape(actions.shape)
        x = torch.cat([cond, actions], 1)
        return x + self.mlp(norm(self.norm3, x, 2))


class DiT(nn.Module):
    """``forward(noisy [B R, T, A], tau [B R], cognitive [B R, d_c], perceptual [B, N, d_p])
    -> eps [B R, T, A]``: R >= 1 consecutive chunks per perceptual row (the training
    repeats, CFG's conditional and unconditional pair). Their action tokens query that
    row's perceptual tokens together, so the keys and values are projected once per row,
    not once per chunk (the same attention: queries do not interact).

    ``forward`` is ``denoise(..., perceptual_kv(perceptual))``; a sampler calls the two
    apart, to project the keys and values once for all its denoising steps."""

    def __init__(
        self,
        action_dim: int,
        chunk: int,
        width: int,
        depth: int,
        heads: int,
        cognitive_width: int,
        perceptual_width: int,
        conditioning: str = "token",
        grid: int | None = None,
    ):
        """``grid``: the side of the patch grid each view's perceptual tokens come from, to
        add its fixed 2-D position encoding to them (None: none)."""
        super().__init__()
        self.width = width
        self.register_buffer(
            "grid_position", None if grid is None else grid_position(grid, perceptual_width), persistent=False
        )
        self.action_in = nn.Linear(action_dim, width)
        self.pos = nn.Parameter(torch.randn(1, chunk + 1, width) * 0.02)
        self.time = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.cond_in = nn.Linear(cognitive_width, width)
        if conditioning not in ("token", "adaln"):
            raise ValueError(f"unknown conditioning {conditioning!r}: use 'token' or 'adaln'")
        adaln = conditioning == "adaln"
        self.blocks = nn.ModuleList(DiTBlock(width, heads, perceptual_width, adaln) for _ in range(depth))
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, action_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def perceptual_kv(self, perceptual: Tensor) -> KeysValues:
        """Each block's perception keys and values of ``perceptual [B, N, d_p]`` (with the
        grid position, when the DiT has one, tiled over the views and frames N holds)."""
        if self.grid_position is not None:
            cells = self.grid_position.shape[0]
            if perceptual.shape[1] % cells:
                raise ValueError(
                    f"{perceptual.shape[1]} perceptual tokens are not whole {cells}-token patch grids: "
                    "action.perceptual_position needs tokens in grids of the encoder's"
                )
            perceptual = perceptual + self.grid_position.repeat(perceptual.shape[1] // cells, 1)
        return [block.perceptual_kv(perceptual) for block in self.blocks]

    def denoise(self, noisy: Tensor, tau: Tensor, cognitive: Tensor, kv: KeysValues) -> Tensor:
        """``noisy [B R, T, A]``, ``tau [B R]``, ``cognitive [B R, d_c]`` and the keys and
        values of B perceptual rows -> eps (or the clean chunk) [B R, T, A]."""
        rows = kv[0][0].shape[0]
        if noisy.shape[0] % rows:
            raise ValueError(
                f"{noisy.shape[0]} chunks for {rows} perceptual rows: "
                "each row needs the same number of consecutive chunks"
            )
        cond = self.time(sinusoidal(tau, self.width)) + self.cond_in(cognitive)
        x = torch.cat([cond[:, None], self.action_in(noisy)], 1) + self.pos[:, : noisy.shape[1] + 1]
        for block, block_kv in zip(self.blocks, kv, strict=True):
            x = block(x, block_kv, cond)
        return self.out(self.norm(x[:, 1:]))

    def forward(self, noisy: Tensor, tau: Tensor, cognitive: Tensor, perceptual: Tensor) -> Tensor:
        return self.denoise(noisy, tau, cognitive, self.perceptual_kv(perceptual))
