"""Pretrained backbones load from a local directory through the code users use for real
weights: tiny DINOv2, SigLIP and LLaMA checkpoints made and saved here."""

from __future__ import annotations

import pytest
import torch
from tokenizers import Tokenizer, models, pre_tokenizers
from transformers import (
    Dinov2Config,
    Dinov2Model,
    LlamaConfig,
    LlamaModel,
    PreTrainedTokenizerFast,
    SiglipVisionConfig,
    SiglipVisionModel,
)

from mvla_rl import MemoryVLAPolicy
from tests.policy_utils import obs, tiny_config

WORDS = [
    "[UNK]",
    "[PAD]",
    "</s>",
    "what",
    "action",
    "should",
    "the",
    "robot",
    "take",
    "to",
    "touch",
    "cup",
    "?",
]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("hf")
    torch.manual_seed(0)
    dino = Dinov2Model(
        Dinov2Config(
            hidden_size=16,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=32,
            image_size=32,
            patch_size=8,
        )
    )
    dino.save_pretrained(root / "dino")
    siglip = SiglipVisionModel(
        SiglipVisionConfig(
            hidden_size=24,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=32,
            image_size=32,
            patch_size=16,
        )
    )
    siglip.save_pretrained(root / "siglip")
    lm = LlamaModel(
        LlamaConfig(
            vocab_size=len(WORDS),
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            num_key_value_heads=2,
            intermediate_size=64,
            max_position_embeddings=128,
        )
    )
    lm.save_pretrained(root / "lm")
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    PreTrainedTokenizerFast(
        tokenizer_object=tok, unk_token="[UNK]", pad_token="[PAD]", eos_token="</s>"
    ).save_pretrained(root / "lm")
    return root


def test_policy_runs_on_local_hf_backbones_and_round_trips(checkpoints, tmp_path):
    cfg = tiny_config(
        vision={"dino_path": str(checkpoints / "dino"), "siglip_path": str(checkpoints / "siglip")},
        cognition={
            "lm_path": str(checkpoints / "lm"),
            "prompt": "what action should the robot take to {instruction} ?",
        },
    )
    torch.manual_seed(0)
    policy = MemoryVLAPolicy(cfg, seed=0).eval()
    # the towers are the saved weights, read back through transformers
    saved = Dinov2Model.from_pretrained(checkpoints / "dino")
    torch.testing.assert_close(
        policy.encoder.dino.model.embeddings.patch_embeddings.projection.weight,
        saved.embeddings.patch_embeddings.projection.weight,
    )
    assert policy.encoder.siglip.grid == 2 and policy.encoder.grid == 4  # SigLIP's grid is resized to DINO's
    assert policy.encoder.cognitive_width == 32
    td = obs(
        torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8), ["touch the cup", "touch cup"], [True, True]
    )
    td.update(policy.initial_state((2,)))
    out = policy(td.clone())
    assert out["action"].shape == (2, 7) and torch.isfinite(out["action"]).all()
    # the cognitive token is the LM's hidden state at the EOS appended to each prompt
    p, c = policy.encode(td)
    assert not torch.allclose(c[0], c[1])
    loaded = MemoryVLAPolicy.from_pretrained(policy.save_pretrained(tmp_path / "ckpt"), seed=0).eval()
    torch.testing.assert_close(loaded(td.clone())["action"], out["action"])


def test_missing_local_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a local Hugging Face checkpoint"):
        MemoryVLAPolicy(tiny_config(vision={"dino_path": str(tmp_path / "nowhere")}))
