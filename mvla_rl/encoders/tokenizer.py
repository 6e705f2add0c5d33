"""Byte-level tokeniser: no vocabulary file, any UTF-8 text."""

from __future__ import annotations

import torch
from torch import Tensor

PAD, BOS, EOS = 256, 257, 258
VOCAB = 259


class ByteTokenizer:
    """``encode(texts) -> (ids [B, S], eos_index [B])``; S = the longest row (at most
    max_len + 2), so a causal LM spends nothing on padding.

    Each row is ``BOS bytes... EOS PAD...``. A text longer than ``max_len`` bytes is an
    error (cutting it would make two instructions that differ past the cut act alike):
    raise ``cognition.max_prompt_bytes`` (a new model: the LM's positions grow with it).
    """

    vocab_size = VOCAB

    def __init__(self, max_len: int):
        self.max_len = max_len
        self._cache: dict[str, list[int]] = {}

    def _ids(self, text: str) -> list[int]:
        ids = self._cache.get(text)
        if ids is None:
            raw = text.encode("utf-8")
            if len(raw) > self.max_len:
                raise ValueError(
                    f"the prompt is {len(raw)} bytes, more than the LM's {self.max_len} "
                    f"(cognition.max_prompt_bytes): {text[:60]!r}...; shorten the instruction "
                    "or train a policy with a larger cognition.max_prompt_bytes"
                )
            ids = [BOS, *raw, EOS]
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
