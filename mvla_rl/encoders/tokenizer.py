"""Byte-level tokeniser: no vocabulary file, any UTF-8 text."""

from __future__ import annotations

import torch
from torch import Tensor

PAD, BOS, EOS = 256, 257, 258
VOCAB = 259


class ByteTokenizer:
    """``encode(texts) -> (ids [B, S], eos_index [B])``; S = the longest row (at most
    max_len + 2), so a causal LM spends nothing on padding.

    Each row is ``BOS bytes... EOS PAD...``; texts longer than ``max_len`` bytes are
    cut at the end (the instruction's tail matters least in our prompts).
    """

    vocab_size = VOCAB

    def __init__(self, max_len: int):
        self.max_len = max_len
        self._cache: dict[str, list[int]] = {}

    def _ids(self, text: str) -> list[int]:
        ids = self._cache.get(text)
        if ids is None:
            ids = [BOS, *list(text.encode("utf-8")[: self.max_len]), EOS]
            if len(self._cache) < 4096:
                self._cache[text] = ids
        return ids

    def encode(self, texts: list[str]) -> tuple[Tensor, Tensor]:
        rows = [self._ids(t) for t in texts]
        ids = torch.full((len(rows), max(len(r) for r in rows)), PAD, dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.tensor(r)
        eos = torch.tensor([len(r) - 1 for r in rows])
        return ids, eos
