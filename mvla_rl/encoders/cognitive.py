"""The cognitive branch: a causal LM reads [visual tokens; prompt] and its hidden state at
the end-of-sequence position is the cognitive token c [B, d_c]."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mvla_rl.encoders.tokenizer import ByteTokenizer


class CausalLM(nn.Module):
    """A nanoGPT-sized decoder over input embeddings (no LM head: we read hidden states).

    ``forward(embeds, at)`` returns the final hidden state at one position per row only:
    the last block then needs keys and values everywhere but queries, attention output
    and MLP at that position alone, which is most of that block's arithmetic (the same
    function as ``forward(embeds)[rows, at]``, up to float rounding)."""

    def __init__(self, vocab: int, width: int, depth: int, heads: int, max_len: int):
        super().__init__()
        self.embed = nn.Embedding(vocab, width)
        self.pos = nn.Parameter(torch.randn(1, max_len, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            width, heads, 4 * width, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)

    def forward(self, embeds: Tensor, at: Tensor | None = None) -> Tensor:
        """``embeds [B, S, w]`` -> hidden states [B, S, w], or [B, w] at positions ``at [B]``."""
        n = embeds.shape[1]
        mask = torch.triu(torch.full((n, n), float("-inf"), device=embeds.device), diagonal=1)
        x = embeds + self.pos[:, :n]
        if at is None:
            return self.norm(self.blocks(x, mask=mask, is_causal=True))
        *first, last = self.blocks.layers
        for layer in first:
            x = layer(x, src_mask=mask, is_causal=True)
        return self.norm(_block_at(last, x, at))


def _block_at(layer: nn.TransformerEncoderLayer, x: Tensor, at: Tensor) -> Tensor:
    """``layer(x, causal mask)[rows, at]`` for a pre-LN layer without dropout (``CausalLM``'s):
    the query at row b's position ``at[b]`` attends to that row's positions up to it."""
    attn = layer.self_attn
    b, n, w = x.shape
    heads = attn.num_heads
    rows = torch.arange(b, device=x.device)
    h = layer.norm1(x)
    wq, wkv = attn.in_proj_weight.split([w, 2 * w])
    bq, bkv = attn.in_proj_bias.split([w, 2 * w])
    q = F.linear(h[rows, at], wq, bq).view(b, heads, 1, w // heads)
    k, v = F.linear(h, wkv, bkv).view(b, n, 2, heads, w // heads).permute(2, 0, 3, 1, 4)
    visible = torch.arange(n, device=x.device) <= at[:, None]  # [B, S]
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=visible[:, None, None])
    y = x[rows, at] + attn.out_proj(y.view(b, w))
    return y + layer.linear2(layer.activation(layer.linear1(layer.norm2(y))))


class BuiltinCognition(nn.Module):
    """Default cognitive branch trained from scratch with the byte tokeniser."""

    def __init__(
        self, visual_width: int, width: int, depth: int, heads: int, max_prompt_bytes: int, visual_tokens: int
    ):
        super().__init__()
        self.tokenizer = ByteTokenizer(max_prompt_bytes)
        self.visual_proj = nn.Linear(visual_width, width)
        self.lm = CausalLM(
            self.tokenizer.vocab_size, width, depth, heads, visual_tokens + max_prompt_bytes + 2
        )
        self.width = width

    def forward(self, visual: Tensor, prompts: list[str]) -> Tensor:
        """visual [B, V, C] (V fixed), prompts: B strings -> c [B, width]."""
        ids, eos = self.tokenizer.encode(prompts)
        ids, eos = ids.to(visual.device), eos.to(visual.device)
        x = torch.cat([self.visual_proj(visual), self.lm.embed(ids)], 1)
        return self.lm(x, at=visual.shape[1] + eos)
