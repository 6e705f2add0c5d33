"""The cognitive branch: a causal LM reads the visual tokens and the prompt, and its hidden
state at the end-of-sequence position is the cognitive token c [B, d_c].

Two layouts of the LM's sequence (``cognition.layout``):
- ``prompt_first``: ``[BOS prompt; visual; EOS]``. Under causal attention the prompt's
  hidden states do not depend on the image, so its keys and values are computed once per
  distinct prompt in a batch (a training batch holds a few instructions over dozens of
  frames) and, in inference, once per prompt for as long as the weights do not change (a
  bounded cache keyed by the prompt text). The frame's part, ``[visual; EOS]``, attends to
  them. Positions: the prompt from 0, the frame's part at the table's last slots, the
  same for every prompt length.
- ``visual_first``: ``[visual; BOS prompt EOS]``, the paper's order (the image, then the
  question); every frame runs the whole sequence.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvla_rl.encoders.tokenizer import PromptTokenizer

KeysValues = list[tuple[Tensor, Tensor]]  # per block: keys, values [B, heads, S, width / heads]


class CausalLM(nn.Module):
    """A nanoGPT-sized pre-LN decoder over input embeddings (no LM head: we read hidden
    states). ``positions`` index the learned position table (default 0..S-1).

    - ``forward(embeds)``: every position's final hidden state [B, S, w]; with ``at [B]``
      only one position per row [B, w]: the last block then needs keys and
      values everywhere but queries, attention output and MLP at that position alone.
    - ``prefix(embeds, positions)``: each block's keys and values of a prefix, and
      ``extend(embeds, positions, past, past_valid)``: the final hidden state at the last
      position of ``embeds`` appended to that prefix. Together the same function as
      ``forward`` on the concatenated sequence (up to float rounding).
    """

    def __init__(self, vocab: int, width: int, depth: int, heads: int, max_len: int):
        super().__init__()
        self.embed = nn.Embedding(vocab, width)
        self.pos = nn.Parameter(torch.randn(1, max_len, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            width, heads, 4 * width, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)

    def _positions(self, n: int, positions: Tensor | None) -> Tensor:
        return self.pos[:, :n] if positions is None else self.pos[0, positions]

    def forward(self, embeds: Tensor, at: Tensor | None = None, positions: Tensor | None = None) -> Tensor:
        """``embeds [B, S, w]`` -> hidden states [B, S, w], or [B, w] at positions ``at [B]``."""
        n = embeds.shape[1]
        mask = torch.triu(torch.full((n, n), float("-inf"), device=embeds.device), diagonal=1)
        x = embeds + self._positions(n, positions)
        if at is None:
            return self.norm(self.blocks(x, mask=mask, is_causal=True))
        *first, last = self.blocks.layers
        for layer in first:
            x = layer(x, src_mask=mask, is_causal=True)
        return self.norm(_block_at(last, x, at))

    def prefix(self, embeds: Tensor, positions: Tensor | None = None) -> KeysValues:
        """Each block's keys and values of ``embeds [U, P, w]`` (rows padded at the end:
        causal, so a row's real tokens never read its padding)."""
        x = embeds + self._positions(embeds.shape[1], positions)
        *first, last = self.blocks.layers
        kv = []
        for layer in first:
            x, block_kv = _block(layer, x)
            kv.append(block_kv)
        kv.append(_keys_values(last, layer_norm=last.norm1(x)))
        return kv

    def extend(self, embeds: Tensor, positions: Tensor, past: KeysValues, past_valid: Tensor) -> Tensor:
        """The final hidden state [B, w] at the last of ``embeds [B, S, w]`` (at table
        ``positions [S]``), which follow the prefix ``past`` (``prefix``'s output, one row
        per row of ``embeds``) whose real positions are ``past_valid [B, P]``."""
        x = embeds + self.pos[0, positions]
        layers = self.blocks.layers
        for i, (layer, block_past) in enumerate(zip(layers, past, strict=True)):
            x, _ = _block(layer, x, block_past, past_valid, last_only=i == len(layers) - 1)
        return self.norm(x[:, -1])


def _keys_values(layer: nn.TransformerEncoderLayer, layer_norm: Tensor) -> tuple[Tensor, Tensor]:
    attn = layer.self_attn
    b, n, w = layer_norm.shape
    _, wkv = attn.in_proj_weight.split([w, 2 * w])
    _, bkv = attn.in_proj_bias.split([w, 2 * w])
    k, v = F.linear(layer_norm, wkv, bkv).view(b, n, 2, attn.num_heads, -1).permute(2, 0, 3, 1, 4)
    return k, v


def _block(
    layer: nn.TransformerEncoderLayer,
    x: Tensor,
    past: tuple[Tensor, Tensor] | None = None,
    past_valid: Tensor | None = None,
    last_only: bool = False,
) -> tuple[Tensor, tuple[Tensor, Tensor]]:
    """One pre-LN layer of ``CausalLM`` (no dropout) on ``x [B, S, w]``, causal, after the
    keys and values ``past`` ([B, heads, P, d], real where ``past_valid [B, P]``). Returns
    the output (at the last position only if ``last_only``) and this segment's keys and
    values."""
    attn = layer.self_attn
    b, n, w = x.shape
    heads = attn.num_heads
    q, k, v = (
        F.linear(layer.norm1(x), attn.in_proj_weight, attn.in_proj_bias).view(b, n, 3, heads, -1).unbind(2)
    )
    q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
    if last_only:
        q, x = q[:, :, -1:], x[:, -1:]
    if past is None:
        y = F.scaled_dot_product_attention(q, k, v, is_causal=not last_only)
    else:
        causal = torch.ones(n, n, dtype=torch.bool, device=x.device).tril()[-q.shape[2] :]
        mask = torch.cat(
            [past_valid[:, None, None, :].expand(b, 1, q.shape[2], -1), causal.expand(b, 1, -1, -1)], -1
        )
        y = F.scaled_dot_product_attention(
            q, torch.cat([past[0], k], 2), torch.cat([past[1], v], 2), attn_mask=mask
        )
    y = x + attn.out_proj(y.transpose(1, 2).reshape(b, -1, w))
    return y + layer.linear2(layer.activation(layer.linear1(layer.norm2(y)))), (k, v)


def _block_at(layer: nn.TransformerEncoderLayer, x: Tensor, at: Tensor) -> Tensor:
    """``layer(x, causal mask)[rows, at]`` for a pre-LN layer without dropout (``CausalLM``'s):
    the query at row b's position ``at[b]`` attends to that row's positions up to it."""
    attn = layer.self_attn
    b, n, w = x.shape
    heads = attn.num_heads
    rows = torch.arange(b, device=x.device)
    h = layer.norm1(x)
    wq, _ = attn.in_proj_weight.split([w, 2 * w])
    bq, _ = attn.in_proj_bias.split([w, 2 * w])
    q = F.linear(h[rows, at], wq, bq).view(b, heads, 1, w // heads)
    k, v = _keys_values(layer, h)
    visible = torch.arange(n, device=x.device) <= at[:, None]  # [B, S]
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=visible[:, None, None])
    y = x[rows, at] + attn.out_proj(y.view(b, w))
    return y + layer.linear2(layer.activation(layer.linear1(layer.norm2(y))))


class BuiltinCognition(nn.Module):
    """Default cognitive branch, trained from scratch: ``forward(visual [B, V, C], prompts)
    -> c [B, width]`` (V fixed), in ``layout`` (see the module doc)."""

    cache_size = 256  # prompts whose keys and values inference keeps (least recently used go)

    def __init__(
        self,
        visual_width: int,
        width: int,
        depth: int,
        heads: int,
        tokenizer: PromptTokenizer,
        vocab_size: int,
        visual_tokens: int,
        layout: str = "prompt_first",
    ):
        super().__init__()
        if layout not in ("prompt_first", "visual_first"):
            raise ValueError(f"unknown cognition.layout {layout!r}: use 'prompt_first' or 'visual_first'")
        if tokenizer.vocab_size > vocab_size:
            raise ValueError(
                f"the tokeniser has {tokenizer.vocab_size} tokens, more than cognition.vocab_size="
                f"{vocab_size}: raise cognition.vocab_size"
            )
        self.tokenizer = tokenizer
        self.layout = layout
        self.visual_proj = nn.Linear(visual_width, width)
        self.max_len = visual_tokens + tokenizer.max_len + 2
        self.lm = CausalLM(vocab_size, width, depth, heads, self.max_len)
        self.width = width
        self._cache: OrderedDict[str, KeysValues] = OrderedDict()
        self._cache_stamp: tuple = ()

    def forward(self, visual: Tensor, prompts: list[str]) -> Tensor:
        if self.layout == "visual_first":
            ids, eos = self.tokenizer.encode(prompts)
            ids, eos = ids.to(visual.device), eos.to(visual.device)
            x = torch.cat([self.visual_proj(visual), self.lm.embed(ids)], 1)
            return self.lm(x, at=visual.shape[1] + eos)
        distinct = list(dict.fromkeys(prompts))
        row = {p: i for i, p in enumerate(distinct)}
        inverse = torch.tensor([row[p] for p in prompts], device=visual.device)
        past, valid = self.prompt_keys_values(distinct)
        eos = self.lm.embed.weight[self.tokenizer.eos].expand(visual.shape[0], 1, -1)
        x = torch.cat([self.visual_proj(visual), eos], 1)
        positions = torch.arange(self.max_len - x.shape[1], self.max_len, device=visual.device)
        return self.lm.extend(x, positions, [(k[inverse], v[inverse]) for k, v in past], valid[inverse])

    def prompt_keys_values(self, prompts: list[str]) -> tuple[KeysValues, Tensor]:
        """Each block's keys and values of ``[BOS prompt]`` for U distinct prompts, padded
        to the longest ([U, heads, P, d]), and which positions are real [U, P]. Without
        gradients (inference), a prompt's are kept until the weights change."""
        if torch.is_grad_enabled():
            ids, lengths = self._ids(prompts)
            return self.lm.prefix(self.lm.embed(ids)), self._valid(lengths)
        self._check_stamp()
        missing = [p for p in prompts if p not in self._cache]
        if missing:
            ids, lengths = self._ids(missing)
            kv = self.lm.prefix(self.lm.embed(ids))
            for i, (p, n) in enumerate(zip(missing, lengths, strict=True)):
                self._cache[p] = [(k[i, :, :n], v[i, :, :n]) for k, v in kv]
        for p in prompts:
            self._cache.move_to_end(p)
        per_prompt = [self._cache[p] for p in prompts]
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        lengths = [kv[0][0].shape[1] for kv in per_prompt]
        n = max(lengths)

        def stacked(i: int, j: int) -> Tensor:
            return torch.stack([F.pad(kv[i][j], (0, 0, 0, n - kv[i][j].shape[1])) for kv in per_prompt])

        return [(stacked(i, 0), stacked(i, 1)) for i in range(len(per_prompt[0]))], self._valid(lengths)

    def _ids(self, prompts: list[str]) -> tuple[Tensor, list[int]]:
        """``[BOS prompt PAD...]`` rows [U, P] and their lengths."""
        rows = [[self.tokenizer.bos, *self.tokenizer.tokens(p)] for p in prompts]
        ids = torch.full((len(rows), max(len(r) for r in rows)), self.tokenizer.pad, dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.tensor(r)
        return ids.to(self.lm.pos.device), [len(r) for r in rows]

    def _valid(self, lengths: list[int]) -> Tensor:
        device = self.lm.pos.device
        return torch.arange(max(lengths), device=device) < torch.tensor(lengths, device=device)[:, None]

    def _check_stamp(self) -> None:
        """Forget the cached keys and values once any LM weight changed (an optimiser
        step, ``load_state_dict``, a move to another device)."""
        stamp = tuple((p.data_ptr(), p._version) for p in self.lm.parameters())
        if stamp != self._cache_stamp:
            self._cache.clear()
            self._cache_stamp = stamp
