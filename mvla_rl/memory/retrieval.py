"""Memory retrieval (cross-attention with timestep encoding on the keys) and gate fusion."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvla_rl.compiled import Backend, CompiledCall


def sinusoidal(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding of (possibly fractional) steps ``t [...] -> [..., dim]``."""
    return _sinusoidal(t, _frequencies(dim, max_period, t.device), dim)


def _frequencies(dim: int, max_period: float, device: torch.device | str | None = None) -> Tensor:
    half = dim // 2
    return torch.exp(-math.log(max_period) * torch.arange(half, device=device, dtype=torch.float32) / half)


def _sinusoidal(t: Tensor, freqs: Tensor, dim: int) -> Tensor:
    args = t.float()[..., None] * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], -1)
    return F.pad(emb, (0, dim % 2)) if dim % 2 else emb


class TimestepEncoder(nn.Module):
    """sinusoidal(t) -> Linear -> SiLU -> Linear, to the stream width."""

    def __init__(self, width: int):
        super().__init__()
        self.width = width
        self.mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.register_buffer("freqs", _frequencies(width, 10000.0), persistent=False)

    def forward(self, t: Tensor) -> Tensor:
        return self.mlp(_sinusoidal(t, self.freqs, self.width))


def project_heads(x: Tensor, weight: Tensor, bias: Tensor, heads: int) -> Tensor:
    """``x [B, N, D_in]`` -> ``F.linear(x, weight, bias)`` split into heads [B, H, N, D / H]:
    one attention projection of ``nn.MultiheadAttention``'s, run outside the module."""
    return F.linear(x, weight, bias).unflatten(-1, (heads, -1)).transpose(1, 2)


class RetrievalLayer(nn.Module):
    """Cross-attention (query: current tokens; key: memory + TE; value: memory),
    residual + LayerNorm, FFN (D -> 4D -> D, GELU), residual + LayerNorm.

    The attention keeps ``nn.MultiheadAttention``'s parameters (``attn.in_proj_*``,
    ``attn.out_proj``) but runs them through ``scaled_dot_product_attention`` directly:
    on a CPU at batch 1 the module's per-call checks and reshapes cost more than its
    arithmetic, and a policy call runs four of these layers. ``shared_qk``: the keys are
    projected with the queries' weights (the key rows of ``in_proj_*`` go unused), so a
    current token attends most to the stored tokens most like it from the start: a lookup
    by content, where separate projections begin with none. ``key_init="query"`` starts
    the key projection as a copy of the query one and lets them learn apart. ``qk_norm``:
    cosine scores times a learnable per-head temperature (QK-norm, as in ViT-22B), so the
    attention's sharpness is one parameter, not the norms of two projections.
    """

    def __init__(
        self,
        width: int,
        heads: int,
        shared_qk: bool = False,
        key_init: str = "random",
        qk_norm: bool = False,
    ):
        super().__init__()
        if key_init not in ("random", "query"):
            raise ValueError(f"unknown memory.key_init {key_init!r}: use 'random' or 'query'")
        self.heads = heads
        self.shared_qk = shared_qk
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        if key_init == "query":  # the key projection starts as a copy of the query one (then learns apart)
            with torch.no_grad():
                self.attn.in_proj_weight[width : 2 * width] = self.attn.in_proj_weight[:width]
                self.attn.in_proj_bias[width : 2 * width] = self.attn.in_proj_bias[:width]
        # QK-norm: unit queries and keys per head, scores = cosine x a learnable temperature
        # per head (started at sqrt(head width), the dot product's scale for unit-variance rows)
        self.log_temperature = (
            nn.Parameter(torch.full((heads, 1, 1), 0.5 * math.log(width // heads))) if qk_norm else None
        )
        self.norm1 = nn.LayerNorm(width)
        self.ffn = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))
        self.norm2 = nn.LayerNorm(width)

    def forward(
        self,
        q: Tensor,
        k: Tensor,
        v: Tensor,
        ignore: Tensor | None,
        need_weights: bool = False,
        position: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """``ignore [B, Nk]`` (True: padding) as ``key_padding_mask``; ``position`` [Nq, D]
        added to the queries where they are projected (not to the residual stream). Returns
        the updated queries and, if asked, the head-averaged attention [B, Nq, Nk]."""
        b, n, d = q.shape
        w, bias = self.attn.in_proj_weight, self.attn.in_proj_bias
        qh = project_heads(q if position is None else q + position, w[:d], bias[:d], self.heads)
        rows = slice(0, d) if self.shared_qk else slice(d, 2 * d)
        kh = project_heads(k, w[rows], bias[rows], self.heads)
        vh = project_heads(v, w[2 * d :], bias[2 * d :], self.heads)
        scale = 1.0 / math.sqrt(d // self.heads)
        if self.log_temperature is not None:
            qh = F.normalize(qh, dim=-1) * self.log_temperature.exp()
            kh, scale = F.normalize(kh, dim=-1), 1.0
        keep = None if ignore is None else ~ignore[:, None, None, :]
        weights = None
        if need_weights:
            scores = (qh @ kh.transpose(-1, -2)) * scale
            if keep is not None:
                scores = scores.masked_fill(~keep, float("-inf"))
            attention = scores.softmax(-1)
            h, weights = attention @ vh, attention.mean(1)
        else:
            h = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=keep, scale=scale)
        h = self.attn.out_proj(h.transpose(1, 2).reshape(b, n, d))
        q = self.norm1(q + h)
        return self.norm2(q + self.ffn(q)), weights


def occupied(valid: Tensor) -> int:
    """The slots up to the last valid entry of any row of ``valid [B, L]`` (at least one):
    a bank filling up (a training window, an episode's first L steps) needs no more."""
    last = (valid * torch.arange(1, valid.shape[1] + 1, device=valid.device)).amax()
    return max(int(last), 1)


class MemoryStream(nn.Module):
    """Retrieval over one stream's bank, then fusion with the current tokens.

    ``forward(x [B, N, D], entries [B, L, N, D], times [B, L], valid [B, L])`` returns
    the memory-augmented tokens [B, N, D] and, with ``need_weights``, the last layer's
    attention mass per entry [B, L] (averaged over heads and queries; zeros for an
    empty bank), else None. An empty bank retrieves the current tokens, so both fusions
    then return them unchanged. Only the slots up to the last entry are read (the same
    attention: the empty ones are masked out).
    """

    def __init__(
        self,
        width: int,
        layers: int,
        heads: int,
        fusion: str,
        timestep_encoding: bool,
        shared_qk: bool = False,
        key_init: str = "random",
        qk_norm: bool = False,
        gate_bias: float = 0.0,
        compiled: Backend = "eager",
        token_positions: int = 0,
    ):
        """``compiled``: how inference runs a full bank's retrieval (``mvla_rl.compiled``);
        ``token_positions``: N > 0 adds a learned embedding of a token's place in its frame
        (0..N-1) to the queries and the keys, so a current token can look up the stored token
        at its own place (0: none, the paper's). It starts as independent unit-variance draws,
        as large as the layer-normed tokens and nearly orthogonal between places, so that
        with query-initialised keys the same place starts out preferred."""
        super().__init__()
        if fusion not in ("gate", "add"):
            raise ValueError(f"unknown fusion {fusion!r}: use 'gate' or 'add'")
        self.position = nn.Parameter(torch.randn(token_positions, width)) if token_positions else None
        self.layers = nn.ModuleList(
            RetrievalLayer(width, heads, shared_qk, key_init, qk_norm) for _ in range(layers)
        )
        self.te = TimestepEncoder(width) if timestep_encoding else None
        self.fusion = fusion
        if fusion == "gate":
            self.gate = nn.Linear(2 * width, width)
            nn.init.normal_(self.gate.weight, std=1e-3)
            nn.init.constant_(self.gate.bias, gate_bias)  # sigmoid(gate_bias): the retrieved side's share
        # every slot valid (a rollout's steady state): no mask, no empty bank, one traced graph
        self.full_bank = CompiledCall(_FullBank(self), compiled, owner=self, field="execution.compiled")

    def forward(
        self, x: Tensor, entries: Tensor, times: Tensor, valid: Tensor, need_weights: bool = False
    ) -> tuple[Tensor, Tensor | None]:
        capacity = entries.shape[1]
        used = occupied(valid)
        if used < capacity:  # slots past every row's last entry: no keys to project or attend to
            entries, times, valid = entries[:, :used], times[:, :used], valid[:, :used]
        if not need_weights and bool(valid.all()):
            return self.full_bank(x, entries, times), None
        b, cap, n, d = entries.shape
        values, keys = self._keys_values(entries, times)
        empty = ~valid.any(-1)
        any_empty = bool(empty.any())
        ignore = None  # a full bank (the steady state of a rollout) needs no attention mask
        if not bool(valid.all()):
            ignore = ~valid[:, :, None].expand(-1, -1, n).flatten(1)
            ignore[:, 0] &= ~empty  # an empty bank attends to one slot; replaced below
        h, weights = x, None
        for i, layer in enumerate(self.layers):
            last = need_weights and i == len(self.layers) - 1
            h, weights = layer(h, keys, values, ignore, last, self.position)
        if weights is not None:
            weights = weights.mean(1).view(b, cap, n).sum(-1) * (~empty)[:, None]
            weights = F.pad(weights, (0, capacity - cap))
        retrieved = torch.where(empty[:, None, None], x, h) if any_empty else h
        if self.fusion == "add":  # nothing to add from an empty bank
            added = torch.where(empty[:, None, None], torch.zeros_like(h), h) if any_empty else h
            return x + added, weights
        return self._fuse(x, retrieved), weights

    def _keys_values(self, entries: Tensor, times: Tensor) -> tuple[Tensor, Tensor]:
        """The bank's values [B, L N, D] and keys (with the timestep encoding) [B, L N, D]."""
        keys = entries if self.te is None else entries + self.te(times)[:, :, None]
        if self.position is not None:  # [N, D]: the same place in every entry
            keys = keys + self.position
        return entries.flatten(1, 2), keys.flatten(1, 2)

    def _fuse(self, x: Tensor, retrieved: Tensor) -> Tensor:
        if self.fusion == "add":
            return x + retrieved
        g = torch.sigmoid(self.gate(torch.cat([x, retrieved], -1)))
        return g * retrieved + (1 - g) * x

    def retrieve_full(self, x: Tensor, entries: Tensor, times: Tensor) -> Tensor:
        """``forward`` where every slot is valid (no attention weights)."""
        values, keys = self._keys_values(entries, times)
        h = x
        for layer in self.layers:
            h, _ = layer(h, keys, values, None, False, self.position)
        return self._fuse(x, h)


class _FullBank(nn.Module):
    """``MemoryStream.retrieve_full`` as a module (what tracing takes)."""

    def __init__(self, stream: MemoryStream):
        super().__init__()
        self.stream = stream

    def forward(self, x: Tensor, entries: Tensor, times: Tensor) -> Tensor:
        return self.stream.retrieve_full(x, entries, times)
