"""The imitation loss as a TorchRL LossModule, in a user's own training loop."""

from __future__ import annotations

import pytest
import torch
from torchrl.objectives import LossModule

from mvla_rl.training.loss import DiffusionImitationLoss
from tests.policy_utils import tiny_policy
from tests.test_distributed import _batch, _policy


def test_the_loss_module_gives_the_policys_loss_and_carries_the_bank():
    policy = _policy()
    loss_fn = DiffusionImitationLoss(policy)
    assert isinstance(loss_fn, LossModule)
    batch = _batch()
    out = loss_fn(batch)
    loss, final = policy.loss(batch)
    torch.testing.assert_close(out["loss_diffusion"], loss)  # fixed diffusion draws: the same value
    assert out["final_state", "memory", "step"].squeeze(-1).tolist() == [3, 3, 3, 3]
    torch.testing.assert_close(out["final_state", "memory", "perceptual"], final["memory", "perceptual"])
    assert not out["final_state", "memory", "perceptual"].requires_grad  # no BPTT across steps
    carried = loss_fn(batch.exclude("is_init"), state=out["final_state"])  # stream: the bank goes on
    assert carried["final_state", "memory", "step"].squeeze(-1).tolist() == [6, 6, 6, 6]
    assert not torch.allclose(carried["loss_diffusion"], out["loss_diffusion"])  # the past matters


def test_a_few_steps_of_a_plain_torch_loop_lower_the_loss():
    policy = _policy()
    loss_fn = DiffusionImitationLoss(policy)
    opt = torch.optim.Adam(loss_fn.parameters(), lr=1e-3)
    batch = _batch()
    first = float(loss_fn(batch)["loss_diffusion"])
    for _ in range(20):
        out = loss_fn(batch)
        opt.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()
    assert float(loss_fn(batch)["loss_diffusion"]) < 0.7 * first


def _aux_policy(weight: float, tokens: str = "mean"):
    action = {"cfg_dropout": 0.0, "aux_weight": weight, "aux_tokens": tokens}
    policy = tiny_policy(True, action=action).train()
    policy.normalizer.low.fill_(-1.0)
    policy.normalizer.high.fill_(1.0)
    return policy


@pytest.mark.parametrize("tokens", ["mean", "all"])
def test_the_auxiliary_head_adds_its_weighted_regression_and_reaches_the_retrieval_not_the_dit(tokens):
    policy, batch = _aux_policy(0.5, tokens), _batch()
    with_aux = policy.loss(batch)[0]
    head, policy.aux_head = policy.aux_head, None
    diffusion = policy.loss(batch)[0]
    policy.aux_head = head
    aux = with_aux - diffusion
    assert float(aux) > 0
    policy.config.action.aux_weight = 1.0  # the term is linear in its weight
    torch.testing.assert_close(policy.loss(batch)[0] - diffusion, 2 * aux)
    policy.zero_grad()
    aux.backward()  # the auxiliary term alone
    grads = {n: p.grad for n, p in policy.named_parameters()}
    assert all(g is None or float(g.abs().sum()) == 0 for n, g in grads.items() if n.startswith("expert."))
    retrieval = [g for n, g in grads.items() if n.startswith("memory.") and g is not None]
    assert retrieval and sum(float(g.abs().sum()) for g in retrieval) > 0
    if tokens == "all":  # every token's place is read: a change to one token alone changes the answer
        p, c = torch.zeros(1, 16, 16), torch.zeros(1, 32)
        moved = p.clone()
        moved[0, 3] += 1.0
        rolled = torch.roll(moved, 1, dims=1)  # the same tokens, another place: the mean is the same
        assert not torch.allclose(policy.aux_chunk(moved, c), policy.aux_chunk(rolled, c))
    with pytest.raises(ValueError, match="aux_weight=-1.0 must be >= 0"):
        _aux_policy(-1.0)


def test_the_auxiliary_head_is_not_used_at_inference_and_round_trips(tmp_path):
    policy = _aux_policy(1.0).eval()
    plain = tiny_policy(True, action={"cfg_dropout": 0.0}).eval()
    missing, unexpected = plain.load_state_dict(policy.state_dict(), strict=False)
    assert not missing and unexpected and all(k.startswith("aux_head.") for k in unexpected)
    obs = _batch()[:, 0].exclude("vla_action")
    with policy.stateless(), plain.stateless():
        torch.testing.assert_close(policy(obs.clone())["action"], plain(obs.clone())["action"])
    policy.save_pretrained(tmp_path / "p")
    loaded = type(policy).from_pretrained(tmp_path / "p")
    assert loaded.aux_head is not None and loaded.config.action.aux_weight == 1.0
    torch.testing.assert_close(loaded.aux_head[0].weight, policy.aux_head[0].weight)


def _unit_policy(**action):
    """A tiny MemoryVLA in training mode whose normaliser is the identity on [-1, 1]."""
    policy = tiny_policy(True, action={"cfg_dropout": 0.0, **action}).train()
    policy.normalizer.low.fill_(-1.0)
    policy.normalizer.high.fill_(1.0)
    return policy


def _with_and_without(policy, batch, head: str):
    """The loss of ``batch`` with the policy's read-out head ``head`` and without it."""
    with_head = policy.loss(batch)[0]
    kept = getattr(policy, head)
    setattr(policy, head, None)
    without = policy.loss(batch)[0]
    setattr(policy, head, kept)
    return with_head, without


def test_the_foresight_head_regresses_the_next_decisions_chunk_from_the_frames_before_it():
    policy = _unit_policy(foresight_weight=0.5)
    batch = _batch()
    b, t = batch.batch_size
    with pytest.raises(ValueError, match="foresight_weight=0.5 needs the batch's"):
        policy.loss(batch)
    ahead = torch.rand(b, t, *batch["vla_action", "chunk"].shape[2:]) * 2 - 1
    pad = torch.ones(b, t, ahead.shape[2], dtype=torch.bool)
    pad[:, 0] = False  # only the first frame of each window has a decision ahead
    batch["vla_action", "foresight"], batch["vla_action", "foresight_is_pad"] = ahead, pad
    with_foresight, diffusion = _with_and_without(policy, batch, "foresight_head")
    head = policy.foresight_head
    term = with_foresight - diffusion
    # the term is the head's MSE on the first frames alone
    with torch.no_grad():
        p, c, _ = policy._temporal(batch, batch["is_init"].reshape(b, t), start=None, sequence=True)
        pred = policy.aux_chunk(p, c, head).view(b, t, *ahead.shape[2:])
        expected = 0.5 * (pred[:, 0] - ahead[:, 0]).pow(2).mean()
    torch.testing.assert_close(term, expected)
    batch["vla_action", "foresight"][:, 1:] += 10.0  # targets under the padding do not count
    torch.testing.assert_close(policy.loss(batch)[0], with_foresight)
    policy.zero_grad()
    term.backward()  # reaches the memory (what is written and carried), not the DiT
    grads = {n: p.grad for n, p in policy.named_parameters()}
    assert all(g is None or float(g.abs().sum()) == 0 for n, g in grads.items() if n.startswith("expert."))
    memory = [g for n, g in grads.items() if n.startswith("memory.") and g is not None]
    assert memory and sum(float(g.abs().sum()) for g in memory) > 0


def test_readout_norm_makes_the_heads_blind_to_what_every_frame_shares():
    normed = tiny_policy(True, action={"aux_weight": 1.0, "readout_norm": True}).train()
    plain = tiny_policy(True, action={"aux_weight": 1.0}).train()
    torch.manual_seed(0)
    p, c = torch.randn(8, 16, 16), torch.randn(8, 32)
    shifted = (p + 5.0, c - 3.0)  # a common part added to every frame, as the static scene
    torch.testing.assert_close(normed.aux_chunk(*shifted), normed.aux_chunk(p, c), atol=1e-4, rtol=1e-4)
    assert not torch.allclose(plain.aux_chunk(*shifted), plain.aux_chunk(p, c), atol=1e-2)
    scaled = normed.aux_chunk(p * 0.1, c * 0.1)  # and a small variation is read as a large one
    torch.testing.assert_close(scaled, normed.aux_chunk(p, c), atol=1e-2, rtol=1e-2)


@pytest.mark.parametrize("context", ["mean", "all"])
def test_the_foresight_context_is_the_decision_frames_encoder_tokens(context):
    policy = _unit_policy(foresight_weight=0.5, foresight_context=context)
    batch = _batch()
    b, t = batch.batch_size
    ahead = torch.rand(b, t, *batch["vla_action", "chunk"].shape[2:]) * 2 - 1
    pad = torch.zeros(b, t, ahead.shape[2], dtype=torch.bool)
    batch["vla_action", "foresight"], batch["vla_action", "foresight_is_pad"] = ahead, pad
    with pytest.raises(ValueError, match=f"foresight_context={context} needs the batch's"):
        policy.loss(batch)
    at = torch.full((b, t), -1, dtype=torch.long)
    at[:, 0] = t - 1  # the first frame's decision is the window's last frame; no other frame has one
    batch["vla_action", "foresight_at"] = at
    with_foresight, diffusion = _with_and_without(policy, batch, "foresight_head")
    head = policy.foresight_head
    with torch.no_grad():
        p, c, _ = policy._temporal(batch, batch["is_init"].reshape(b, t), start=None, sequence=True)
        encoded = policy._encode(*policy.inputs(batch))[0].view(b, t, -1, p.shape[-1])
        seen = encoded[:, t - 1]  # the decision frame's encoder tokens: their mean, or all
        seen = seen.mean(1) if context == "mean" else seen.flatten(1)
        first = p.view(b, t, *p.shape[1:])[:, 0].mean(1), c.view(b, t, -1)[:, 0]
        pred = head(torch.cat([*first, seen], -1))
        expected = 0.5 * (pred.view(b, *ahead.shape[2:]) - ahead[:, 0]).pow(2).mean()
    torch.testing.assert_close(with_foresight - diffusion, expected)
    with pytest.raises(ValueError, match="reads a context"):
        policy.aux_chunk(p, c, head)


def test_the_recall_head_regresses_the_episodes_first_frame_from_the_frames_after_it():
    policy = _unit_policy(recall_weight=2.0)
    batch = _batch()
    b, t = batch.batch_size
    batch["is_init"][1] = False  # window 1 starts mid-episode: no first frame, no target
    batch["is_init"][2, 1] = True  # window 2: a new episode starts at its second frame
    with_recall, diffusion = _with_and_without(policy, batch, "recall_head")
    head = policy.recall_head
    with torch.no_grad():
        p, c, _ = policy._temporal(batch, batch["is_init"].reshape(b, t), start=None, sequence=True)
        mean = policy._encode(*policy.inputs(batch))[0].mean(1).view(b, t, -1)
        # (window, frame, its first frame): the frames after an episode's first in the window
        rows = [(0, 1, 0), (0, 2, 0), (2, 2, 1), (3, 1, 0), (3, 2, 0)]
        target = torch.stack([mean[w, f] for w, _, f in rows])
        target = (target - target.mean(0)) / (target.std(0, correction=0) + 1e-5)
        p, c = p.view(b, t, *p.shape[1:]), c.view(b, t, -1)
        pred = head(torch.stack([torch.cat([p[w, s].mean(0), c[w, s]]) for w, s, _ in rows]))
        expected = 2.0 * (pred - target).pow(2).mean()
    torch.testing.assert_close(with_recall - diffusion, expected)
    policy.zero_grad()
    (with_recall - diffusion).backward()  # reaches the memory; the target takes no gradient
    grads = {n: q.grad for n, q in policy.named_parameters()}
    memory = [g for n, g in grads.items() if n.startswith("memory.") and g is not None]
    assert memory and sum(float(g.abs().sum()) for g in memory) > 0
    with pytest.raises(ValueError, match="recall_weight=-1.0 must be >= 0"):
        tiny_policy(True, action={"recall_weight": -1.0})


def test_binned_read_out_heads_classify_each_action_value_and_read_back_its_expected_value():
    policy = _unit_policy(aux_weight=1.0, readout_bins=5)
    batch = _batch()
    with_head, without = _with_and_without(policy, batch, "aux_head")
    p, c = torch.randn(3, 16, 16), torch.randn(3, 32)
    logits = policy._readout(p, c, policy.aux_head, None)
    ac = policy.config.action
    assert logits.shape == (3, ac.chunk, ac.action_dim, 5)
    centres = torch.linspace(-1, 1, 5)
    torch.testing.assert_close(policy.aux_chunk(p, c), logits.softmax(-1) @ centres)
    target = torch.rand(3, ac.chunk, ac.action_dim) * 2.4 - 1.2  # some past the bounds: the end bins
    label = (target.clamp(-1, 1)[..., None] - centres).abs().argmin(-1)  # each value's nearest bin
    by_hand = -logits.log_softmax(-1).gather(-1, label[..., None]).squeeze(-1).mean()
    torch.testing.assert_close(policy.readout_loss(policy.aux_head, p, c, target, None), by_hand)
    assert float(with_head - without) > 0
    for bad in (1, -2):
        with pytest.raises(ValueError, match=f"readout_bins={bad}: use 0"):
            _unit_policy(readout_bins=bad)


def test_the_choice_head_classifies_the_decision_frames_place_and_no_other_frame():
    policy = _unit_policy(choice_weight=2.0, choice_classes=3)
    batch = _batch()
    b, t = batch.batch_size
    with pytest.raises(ValueError, match="choice_weight=2.0 needs the batch's"):
        policy.loss(batch)
    choice = torch.full((b, t), -1, dtype=torch.long)
    choice[0, 1], choice[2, 2] = 2, 0  # two decision frames in the batch
    batch["vla_action", "choice"] = choice
    with_choice, diffusion = _with_and_without(policy, batch, "choice_head")
    with torch.no_grad():
        p, c, _ = policy._temporal(batch, batch["is_init"].reshape(b, t), start=None, sequence=True)
        p, c = p.view(b, t, *p.shape[1:]), c.view(b, t, -1)
        rows = [(0, 1, 2), (2, 2, 0)]
        logits = policy.choice_head(torch.stack([torch.cat([p[w, f].mean(0), c[w, f]]) for w, f, _ in rows]))
        by_hand = -logits.log_softmax(-1)[[0, 1], [2, 0]].mean()  # the mean over decision frames
    torch.testing.assert_close(with_choice - diffusion, 2.0 * by_hand)
    policy.zero_grad()
    (with_choice - diffusion).backward()  # reaches the memory, not the DiT
    grads = {n: q.grad for n, q in policy.named_parameters()}
    assert all(g is None or float(g.abs().sum()) == 0 for n, g in grads.items() if n.startswith("expert."))
    memory = [g for n, g in grads.items() if n.startswith("memory.") and g is not None]
    assert memory and sum(float(g.abs().sum()) for g in memory) > 0
    batch["vla_action", "choice"] = torch.full((b, t), -1, dtype=torch.long)  # no decision: no term
    torch.testing.assert_close(policy.loss(batch)[0], diffusion)
    with pytest.raises(ValueError, match="choice_classes=1: a choice needs >= 2 places"):
        _unit_policy(choice_weight=1.0, choice_classes=1)


def test_the_choice_condition_gives_the_dit_the_heads_probabilities_and_starts_as_the_paper():
    policy = _unit_policy(choice_weight=1.0, choice_classes=3, choice_condition=True)
    batch = _batch()
    b, t = batch.batch_size
    batch["vla_action", "choice"] = torch.full((b, t), -1, dtype=torch.long)  # no choice term
    p, c = torch.randn(5, 16, 16), torch.randn(5, 32)
    fresh = type(policy)(policy.config)  # the embedding is zero-initialised: the paper's condition
    assert float(fresh.choice_embed.weight.abs().sum() + fresh.choice_embed.bias.abs().sum()) == 0
    with torch.no_grad():
        policy.choice_embed.load_state_dict(fresh.choice_embed.state_dict())
    torch.testing.assert_close(policy.expert_condition(p, c), c)
    with torch.no_grad():
        policy.choice_embed.weight.normal_()
    probs = policy.choice_logits(p, c).softmax(-1)
    expected = c + probs @ policy.choice_embed.weight.T + policy.choice_embed.bias
    torch.testing.assert_close(policy.expert_condition(p, c), expected)
    policy.zero_grad()
    policy.loss(batch)[0].backward()  # the diffusion loss trains the embedding, not the head
    assert float(policy.choice_embed.weight.grad.abs().sum()) > 0
    assert all(q.grad is None or float(q.grad.abs().sum()) == 0 for q in policy.choice_head.parameters())
    # the policy call conditions the DiT on it: another embedding, another chunk
    policy.eval()
    td = _batch()[:, 0].exclude("vla_action")
    td.update(policy.initial_state((b,)))
    first = policy(td.clone())["vla_action", "chunk"]
    with torch.no_grad():
        policy.choice_embed.weight.mul_(5.0)
    assert not torch.allclose(policy(td.clone())["vla_action", "chunk"], first)
    with pytest.raises(ValueError, match="choice_condition reads the choice head"):
        _unit_policy(choice_condition=True)


def test_the_choice_teacher_conditions_the_decision_frames_on_their_true_place_in_training_only():
    policy = _unit_policy(choice_weight=1.0, choice_classes=3, choice_condition=True, choice_teacher=True)
    with torch.no_grad():
        policy.choice_embed.weight.normal_()
        policy.choice_embed.bias.normal_()
    p, c = torch.randn(4, 16, 16), torch.randn(4, 32)
    taught = torch.tensor([2, -1, 0, -1])  # frames 0 and 2 are decisions
    probs = policy.choice_logits(p, c).softmax(-1)
    probs_taught = probs.clone()
    probs_taught[0], probs_taught[2] = torch.tensor([0.0, 0, 1]), torch.tensor([1.0, 0, 0])
    expected = c + probs_taught @ policy.choice_embed.weight.T + policy.choice_embed.bias
    torch.testing.assert_close(policy.expert_condition(p, c, taught=taught), expected)
    torch.testing.assert_close(policy.expert_condition(p, c)[1], expected[1])  # no place: the head's
    # the loss hands the DiT the taught condition; without the switch the head's probabilities
    batch = _batch()
    b, t = batch.batch_size
    choice = torch.full((b, t), -1, dtype=torch.long)
    choice[0, 1], choice[2, 2] = 2, 0
    batch["vla_action", "choice"] = choice
    seen = []
    inner = policy.expert.loss
    policy.expert.loss = lambda p_, cond, *a, **k: seen.append(cond) or inner(p_, cond, *a, **k)
    policy.loss(batch)
    policy.config.action.choice_teacher = False
    policy.loss(batch)
    taught_cond, head_cond = seen
    decisions = (choice >= 0).flatten()
    assert not torch.allclose(taught_cond[decisions], head_cond[decisions])
    torch.testing.assert_close(taught_cond[~decisions], head_cond[~decisions])
    with pytest.raises(ValueError, match="choice_teacher forces the choice condition"):
        _unit_policy(choice_weight=1.0, choice_teacher=True)
