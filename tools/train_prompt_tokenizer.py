"""Train the built-in LM's BPE tokeniser on the suite's prompts and write it where the
policy reads it (``mvla_rl/encoders/prompt_bpe.json``).

    python tools/train_prompt_tokenizer.py

Run it after adding a task or an instruction (a test fails until then). Checkpoints keep
their own copy, so a new file changes new policies only.
"""

from __future__ import annotations

from mvla_rl.config import CognitionConfig
from mvla_rl.data.atomic import write_text
from mvla_rl.encoders.tokenizer import SUITE_BPE, BPETokenizer, suite_prompts


def suite_tokenizer() -> BPETokenizer:
    cfg = CognitionConfig()
    return BPETokenizer.train(suite_prompts(cfg.prompt), cfg.vocab_size, cfg.max_prompt_tokens)


def main() -> None:
    tokenizer = suite_tokenizer()
    write_text(SUITE_BPE, tokenizer.to_str())
    print(f"wrote {SUITE_BPE} ({tokenizer.vocab_size} tokens)")


if __name__ == "__main__":
    main()
