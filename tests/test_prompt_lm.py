"""The built-in LM's prompt: the BPE tokeniser and the prompt-first layout whose prompt keys
and values are computed once per distinct prompt (and cached in inference)."""

from __future__ import annotations

import json
import re

import pytest
import torch
from tensordict import NonTensorStack
from torchrl.envs.utils import step_mdp

from mvla_rl import MemoryVLAPolicy
from mvla_rl.encoders.cognitive import BuiltinCognition, CausalLM
from mvla_rl.encoders.tokenizer import SUITE_BPE, BPETokenizer, ByteTokenizer, make_tokenizer, suite_prompts
from tests.policy_utils import obs, tiny_policy

PROMPT = "What action should the robot take to {instruction}?"


def _perturbed(module: torch.nn.Module, seed: int = 0) -> None:
    """Away from the initialisation, so every branch matters."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))


# ---- the tokeniser -----------------------------------------------------------------------
def test_the_shipped_bpe_is_the_one_trained_on_the_suites_prompts():
    """Adding a task or an instruction fails here until tools/train_prompt_tokenizer.py runs."""
    trained = BPETokenizer.train(suite_prompts(PROMPT), 512, 128)
    assert json.loads(trained.to_str()) == json.loads(SUITE_BPE.read_text())


def test_the_bpe_round_trips_the_suites_prompts_in_a_token_a_word_and_unknown_words_in_bytes():
    bpe, raw = make_tokenizer("bpe", 128), ByteTokenizer(128)
    prompts = suite_prompts(PROMPT)
    for p in prompts:
        ids = bpe.tokens(p)
        assert bpe.decode(ids) == p
        assert len(ids) == len(re.findall(r"'s|\w+|[^\w\s]", p))  # a token a word (with its space) or mark
        assert len(ids) < len(raw.tokens(p)) / 4
    unknown = "zorblax ünïcødé 日本"
    ids = bpe.tokens(unknown)
    assert bpe.decode(ids) == unknown
    assert len(ids) > len(unknown.split())  # unknown words split into pieces
    assert all(3 <= i < bpe.vocab_size for i in ids)  # no specials, nothing out of the vocabulary
    byte_tokens = {bpe.tokenizer.token_to_id(chr(c)) for c in range(33, 127)}
    assert set(bpe.tokens("zq~")) <= byte_tokens  # single bytes at worst


def test_special_ids_and_encode_rows():
    bpe = make_tokenizer("bpe", 128)
    ids, eos = bpe.encode(["touch the cup", "touch"])
    assert ids[0, 0] == bpe.bos and ids[0, eos[0]] == bpe.eos and ids[1, eos[1]] == bpe.eos
    assert (ids[1, eos[1] + 1 :] == bpe.pad).all()
    with pytest.raises(ValueError, match="unknown cognition.tokenizer 'words'"):
        make_tokenizer("words", 128)


# ---- the prompt-first LM: cached prefix == the whole sequence ---------------------------------
@pytest.mark.parametrize("depth", [1, 3])
def test_prefix_then_extend_equals_the_whole_sequence_with_its_gradients(depth):
    torch.manual_seed(0)
    lm = CausalLM(vocab=40, width=32, depth=depth, heads=4, max_len=30)
    _perturbed(lm)
    lengths = [5, 2, 7]  # prompts of different lengths, padded at the end
    prefix = torch.randn(3, 7, 32, requires_grad=True)
    suffix = torch.randn(3, 6, 32, requires_grad=True)
    positions = torch.arange(24, 30)
    valid = torch.arange(7) < torch.tensor(lengths)[:, None]
    fast = lm.extend(suffix, positions, lm.prefix(prefix), valid)
    inputs = [prefix, suffix, *lm.parameters()]
    weights = torch.randn(3, 32)
    grads = torch.autograd.grad((fast * weights).sum(), inputs, allow_unused=True)
    for row, n in enumerate(lengths):  # the reference: row by row, no padding, the plain causal pass
        seq = torch.cat([prefix[row, :n], suffix[row]])[None]
        full = lm(seq, positions=torch.cat([torch.arange(n), positions]))[0, -1]
        torch.testing.assert_close(fast[row], full, rtol=1e-5, atol=1e-5)
    ref = torch.autograd.grad(
        sum(
            (
                lm(
                    torch.cat([prefix[r, :n], suffix[r]])[None],
                    positions=torch.cat([torch.arange(n), positions]),
                )[0, -1]
                * weights[r]
            ).sum()
            for r, n in enumerate(lengths)
        ),
        inputs,
        allow_unused=True,
    )
    for g, r in zip(grads, ref, strict=True):
        if r is None:
            assert g is None or g.abs().max() == 0
        else:
            torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)
    assert grads[0][1, 2:].abs().max() == 0  # row 1's padding reaches nothing


def _cognition(layout: str = "prompt_first", tokenizer: str = "bpe") -> BuiltinCognition:
    torch.manual_seed(0)
    tok = make_tokenizer(tokenizer, 128)
    cog = BuiltinCognition(24, 32, 2, 4, tok, 512, 4, layout)
    _perturbed(cog)
    return cog


def _reference(cog: BuiltinCognition, visual: torch.Tensor, prompts: list[str]) -> torch.Tensor:
    """Row by row, the whole ``[BOS prompt; visual; EOS]`` sequence through the plain pass."""
    out = []
    tok, lm = cog.tokenizer, cog.lm
    for v, p in zip(visual, prompts, strict=True):
        ids = torch.tensor([tok.bos, *tok.tokens(p)])
        x = torch.cat([lm.embed(ids), cog.visual_proj(v), lm.embed.weight[tok.eos][None]])[None]
        suffix = torch.arange(cog.max_len - v.shape[0] - 1, cog.max_len)
        out.append(lm(x, positions=torch.cat([torch.arange(len(ids)), suffix]))[0, -1])
    return torch.stack(out)


def test_several_prompts_in_one_batch_equal_the_whole_sequence_in_training_and_inference():
    cog = _cognition()
    prompts = ["touch the red cup", "find the ball and touch its cup", "touch the red cup", "go", "go"]
    visual = torch.randn(5, 4, 24)
    expected = _reference(cog, visual, prompts)
    torch.testing.assert_close(cog(visual, prompts), expected, rtol=1e-5, atol=1e-5)  # training: no cache
    assert not cog._cache
    with torch.no_grad():
        torch.testing.assert_close(cog(visual, prompts), expected, rtol=1e-5, atol=1e-5)  # fills the cache
        assert set(cog._cache) == set(prompts)
        torch.testing.assert_close(cog(visual, prompts), expected, rtol=1e-5, atol=1e-5)  # reads it
        torch.testing.assert_close(cog(visual[3:], prompts[3:]), expected[3:], rtol=1e-5, atol=1e-5)


def test_the_inference_cache_is_dropped_when_weights_change_and_stays_bounded():
    cog = _cognition()
    visual = torch.randn(2, 4, 24)
    prompts = ["touch the red cup", "go"]
    with torch.no_grad():
        before = cog(visual, prompts)
        cog.lm.blocks.layers[0].linear1.weight.mul_(1.5)  # an optimiser step changes weights in place
        after = cog(visual, prompts)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, _reference(cog, visual, prompts), rtol=1e-5, atol=1e-5)
    fresh = _cognition()
    with torch.no_grad():
        fresh(visual, prompts)
        cog.load_state_dict(fresh.state_dict())
        torch.testing.assert_close(cog(visual, prompts), fresh(visual, prompts), rtol=1e-5, atol=1e-5)
        cog.cache_size = 3
        for i in range(10):
            cog(visual[:1], [f"prompt number {i}"])
        assert list(cog._cache) == [f"prompt number {i}" for i in (7, 8, 9)]


def test_the_visual_first_layout_is_the_paper_order():
    """[visual; BOS prompt EOS]: the prompt follows the image (its own pass per frame)."""
    cog = _cognition("visual_first", "bytes")
    visual, prompts = torch.randn(2, 4, 24), ["touch the red cup", "go"]
    tok, lm = cog.tokenizer, cog.lm
    for v, p, c in zip(visual, prompts, cog(visual, prompts), strict=True):
        x = torch.cat([cog.visual_proj(v), lm.embed(torch.tensor([tok.bos, *tok.tokens(p), tok.eos]))])[None]
        torch.testing.assert_close(c, lm(x)[0, -1], rtol=1e-5, atol=1e-5)


# ---- the policy: cached and uncached episodes act alike ----------------------------------------
def test_an_episode_with_the_prompt_cache_acts_as_one_without_it_across_a_reset():
    prompt_first = {"layout": "prompt_first", "tokenizer": "bpe"}
    cached, uncached = tiny_policy(cognition=prompt_first), tiny_policy(cognition=prompt_first)
    uncached.encoder.cognition.cache_size = 0  # forgets every prompt after the call
    g = torch.Generator().manual_seed(0)
    frames = [torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8, generator=g) for _ in range(5)]
    first = ["touch the red cup", "find the ball and touch its cup", "touch the red cup"]
    after_reset = ["find the ball and touch its cup", "find the ball and touch its cup", "touch the red cup"]
    outs = {}
    for name, policy in (("cached", cached), ("uncached", uncached)):
        td = obs(frames[0], first, [True] * 3, policy)
        actions = []
        for t, frame in enumerate(frames):
            if t == 3:  # env 0 resets with another instruction
                td["is_init"] = torch.tensor([[True], [False], [False]])
                td.set("language_instruction", NonTensorStack.from_list(after_reset))
            td["observation", "image"] = frame
            with torch.no_grad():  # as collectors and evaluation call it
                td = policy(td)
            actions.append(td["action"].clone())
            td = step_mdp(td.set(("next", "observation", "image"), frame), keep_other=True)
            td = td.set("is_init", torch.zeros(3, 1, dtype=torch.bool))
        outs[name] = torch.stack(actions)
    assert len(uncached.encoder.cognition._cache) == 0
    assert len(cached.encoder.cognition._cache) == 2
    torch.testing.assert_close(outs["cached"], outs["uncached"], rtol=1e-5, atol=1e-5)


def test_a_checkpoint_keeps_its_tokeniser_and_an_old_format_loads_as_it_was(tmp_path):
    policy = tiny_policy(cognition={"tokenizer": "bpe"})
    path = policy.save_pretrained(tmp_path / "bpe")
    assert json.loads((path / "tokenizer.json").read_text()) == json.loads(SUITE_BPE.read_text())
    old = tiny_policy(cognition={"tokenizer": "bytes", "layout": "visual_first", "vocab_size": 259})
    path = old.save_pretrained(tmp_path / "old")
    meta = json.loads((path / "config.json").read_text())
    cognition = meta["config"]["cognition"]
    for key in ("tokenizer", "layout", "vocab_size"):
        del cognition[key]
    cognition["max_prompt_bytes"] = cognition.pop("max_prompt_tokens")
    (path / "config.json").write_text(json.dumps({"format": "mvla-policy/1", "config": meta["config"]}))
    loaded = MemoryVLAPolicy.from_pretrained(path, seed=0).eval()
    c = loaded.config.cognition
    assert (c.tokenizer, c.layout, c.vocab_size, c.max_prompt_tokens) == ("bytes", "visual_first", 259, 128)
    td = obs(torch.zeros(2, 3, 32, 32, dtype=torch.uint8), ["a", "b"], [True, True], old)
    torch.testing.assert_close(old.encode(td.clone())[1], loaded.encode(td.clone())[1])


def test_a_tokeniser_larger_than_the_embedding_is_refused():
    with pytest.raises(ValueError, match="more than cognition.vocab_size=300: raise cognition.vocab_size"):
        BuiltinCognition(24, 32, 1, 4, make_tokenizer("bpe", 128), 300, 4)
