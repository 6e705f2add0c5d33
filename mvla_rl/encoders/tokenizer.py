"""Prompt tokenisers of the built-in LM.

``ByteTokenizer``: UTF-8 bytes, no vocabulary file (the world model's text encoder, and
checkpoints that chose it). ``BPETokenizer``: byte-level BPE from the ``tokenizers``
library trained on the suite's prompts, so an instruction is one token per word (about
20 tokens, not about 100 bytes); a word it was not trained on splits into smaller pieces,
down to single bytes, so any text encodes. It is saved with the checkpoint.

Both give ``tokens(text)``, a prompt's ids without specials (a prompt over ``max_len``
tokens is an error: cutting it would make two instructions that differ past the cut act
alike), and ``encode(texts) -> (ids [B, S], eos_index [B])`` with rows
``BOS tokens... EOS PAD...``, S the longest row.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import torch
from torch import Tensor


class PromptTokenizer:
    """What both tokenisers share: the length check, a per-text cache, ``encode``."""

    vocab_size: int
    pad: int
    bos: int
    eos: int
    kind: str

    def __init__(self, max_len: int, field: str = "cognition.max_prompt_tokens"):
        self.max_len = max_len
        self.field = field  # the config field that sets max_len, named in the error
        self._cache: dict[str, list[int]] = {}

    def _split(self, text: str) -> list[int]:
        raise NotImplementedError

    def tokens(self, text: str) -> list[int]:
        ids = self._cache.get(text)
        if ids is None:
            ids = self._split(text)
            if len(ids) > self.max_len:
                raise ValueError(
                    f"the prompt is {len(ids)} {self.kind} tokens, more than the model's {self.max_len} "
                    f"({self.field}): {text[:60]!r}...; shorten the instruction "
                    f"or train a model with a larger {self.field}"
                )
            if len(self._cache) < 4096:
                self._cache[text] = ids
        return ids

    def encode(self, texts: list[str]) -> tuple[Tensor, Tensor]:
        rows = [[self.bos, *self.tokens(t), self.eos] for t in texts]
        ids = torch.full((len(rows), max(len(r) for r in rows)), self.pad, dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.tensor(r)
        return ids, torch.tensor([len(r) - 1 for r in rows])


class ByteTokenizer(PromptTokenizer):
    """Token = UTF-8 byte (0-255), then PAD, BOS, EOS."""

    vocab_size, pad, bos, eos, kind = 259, 256, 257, 258, "byte"

    def _split(self, text: str) -> list[int]:
        return list(text.encode("utf-8"))


SPECIALS = ("<pad>", "<bos>", "<eos>")  # ids 0, 1, 2 of a BPETokenizer


class BPETokenizer(PromptTokenizer):
    """Byte-level BPE (GPT-2's pre-tokenisation: a word with its leading space is the unit
    merges work within), ids 0-2 the specials, then the 256 bytes, then the merges."""

    pad, bos, eos, kind = 0, 1, 2, "BPE"

    def __init__(self, tokenizer, max_len: int):  # tokenizer: a tokenizers.Tokenizer
        super().__init__(max_len)
        self.tokenizer = tokenizer
        self.vocab_size = tokenizer.get_vocab_size()
        if [tokenizer.token_to_id(s) for s in SPECIALS] != [self.pad, self.bos, self.eos]:
            raise ValueError(f"a BPETokenizer needs {SPECIALS} at ids 0, 1, 2")

    @classmethod
    def train(cls, corpus: Iterable[str], vocab_size: int, max_len: int) -> BPETokenizer:
        """Learn at most ``vocab_size`` tokens from ``corpus`` (deterministic: the same
        corpus gives the same tokeniser)."""
        from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

        tokenizer = Tokenizer(models.BPE())
        tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True)
        tokenizer.decoder = decoders.ByteLevel()
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            special_tokens=list(SPECIALS),
            initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
            show_progress=False,
        )
        tokenizer.train_from_iterator(sorted(set(corpus)), trainer)
        return cls(tokenizer, max_len)

    @classmethod
    def from_str(cls, json_text: str, max_len: int) -> BPETokenizer:
        from tokenizers import Tokenizer

        return cls(Tokenizer.from_str(json_text), max_len)

    def to_str(self) -> str:
        """The tokeniser as the ``tokenizers`` library's JSON (``tokenizer.json``)."""
        return self.tokenizer.to_str()

    def _split(self, text: str) -> list[int]:
        return self.tokenizer.encode(text, add_special_tokens=False).ids

    def decode(self, ids: list[int]) -> str:
        return self.tokenizer.decode(ids)


SUITE_BPE = Path(__file__).with_name("prompt_bpe.json")  # made by tools/train_prompt_tokenizer.py


def make_tokenizer(kind: str, max_len: int) -> PromptTokenizer:
    """``"bpe"``: the suite's BPE (``SUITE_BPE``); ``"bytes"``: the byte tokeniser."""
    if kind == "bytes":
        return ByteTokenizer(max_len)
    if kind == "bpe":
        return BPETokenizer.from_str(SUITE_BPE.read_text(), max_len)
    raise ValueError(f"unknown cognition.tokenizer {kind!r}: use 'bpe' or 'bytes'")


def suite_prompts(template: str) -> list[str]:
    """Every instruction of the task suite (MuJoCo and dm-control) inside ``template``:
    the corpus the built-in LM's BPE tokeniser is trained on."""
    import envs
    from envs.registry import DMC_TASKS

    said = {s for name in envs.TASKS for s in envs.task_class(name).instructions()}
    said |= {spec[-1] for spec in DMC_TASKS.values()}
    return [template.format(instruction=s) for s in sorted(said)]
