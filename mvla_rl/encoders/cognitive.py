"""The cognitive branch: a causal LM reads [visual tokens; prompt] and its hidden state at
the end-of-sequence position is the cognitive token c [B, d_c]."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mvla_rl.encoders.tokenizer import ByteTokenizer


class CausalLM(nn.Module):
    """A nanoGPT-sized decoder over input embeddings (no LM head: we read hidden states)."""

    def __init__(self, vocab: int, width: int, depth: int, heads: int, max_len: int):
        super().__init__()
        self.embed = nn.Embedding(vocab, width)
        self.pos = nn.Parameter(torch.randn(1, max_len, width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            width, heads, 4 * width, dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)

    def forward(self, embeds: Tensor) -> Tensor:
        n = embeds.shape[1]
        mask = torch.triu(torch.full((n, n), float("-inf"), device=embeds.device), diagonal=1)
        return self.norm(self.blocks(embeds + self.pos[:, :n], mask=mask, is_causal=True))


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
        h = self.lm(x)
        return h[torch.arange(h.shape[0], device=h.device), visual.shape[1] + eos]
