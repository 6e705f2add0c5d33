"""DPPO pieces: exact chain log-probabilities, PPO direction, stored-state recomputation."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

import envs
from mvla_rl.rl import (
    DPPO_CHAIN_KEY,
    DPPO_TOKENS_KEY,
    DPPOActor,
    DPPOConfig,
    DPPOLoss,
    ValueHead,
    chain_log_prob,
    sample_chain,
)
from tests.policy_utils import obs, tiny_policy

CFG = DPPOConfig(finetune_steps=2, min_std=0.2, act_steps=2)


def _tokens(b: int = 3):
    g = torch.Generator().manual_seed(0)
    return torch.randn(b, 5, 16, generator=g), torch.randn(b, 32, generator=g)


def _sampled(policy, b: int):
    """b fixed first frames, their tokens p, c and a sampled chain, set in the TensorDict."""
    images = torch.randint(
        0, 256, (b, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    td = obs(images, ["touch the cup"] * b, [True] * b).update(policy.initial_state((b,)))
    with torch.no_grad():
        p, c = policy.temporal_tokens(td)
        _, chain = sample_chain(policy.expert, p, c, CFG, torch.Generator().manual_seed(2))
    td.set(DPPO_CHAIN_KEY, chain)
    return td, p, c, chain


def test_chain_log_prob_is_exact_and_recomputes_to_the_sampled_value():
    policy = tiny_policy(True)
    p, c = _tokens()
    chunk, chain = sample_chain(policy.expert, p, c, CFG, torch.Generator().manual_seed(1))
    assert chunk.shape == (3, 4, 7) and chunk.abs().max() <= 1
    assert chain["x"].shape == (3, 2, 4, 7) and chain["log_prob"].shape == (3, 2)
    torch.testing.assert_close(chain["x_next"][:, -1].clamp(-1, 1), chunk)
    again = chain_log_prob(policy.expert, p, c, chain, CFG)
    torch.testing.assert_close(again, chain["log_prob"], rtol=1e-5, atol=1e-4)  # ratio 1 before an update
    # the Gaussian density by hand, for the first fine-tuned step
    from mvla_rl.rl.dppo import _mean, _timesteps

    kv = policy.expert.model.perceptual_kv(p)
    mean = _mean(policy.expert, chain["x"][:, 0], _timesteps(policy.expert)[-2], kv, c)
    z = ((chain["x_next"][:, 0] - mean) / CFG.min_std)[:, :2]  # act_steps = 2 executed actions
    by_hand = (-0.5 * z**2 - math.log(CFG.min_std) - 0.5 * math.log(2 * math.pi)).sum((-1, -2))
    torch.testing.assert_close(again[:, 0], by_hand, rtol=1e-5, atol=1e-4)


def test_ppo_step_raises_the_log_prob_of_advantaged_chains():
    policy = tiny_policy(False).train()
    critic = ValueHead(16, 32)
    loss_fn = DPPOLoss(policy, critic, CFG)
    td, p, c, chain = _sampled(policy, 4)
    td.set("advantage", torch.tensor([[1.0], [1.0], [-1.0], [-1.0]]))
    td.set("value_target", torch.ones(4, 1))
    out = loss_fn(td)
    assert out["clip_fraction"] == 0 and abs(float(out["approx_kl"])) < 1e-5
    cached = loss_fn(td.clone().set(DPPO_TOKENS_KEY, TensorDict({"p": p, "c": c}, [4])))
    torch.testing.assert_close(cached["loss_objective"], out["loss_objective"])  # stored tokens, same loss
    torch.testing.assert_close(cached["loss_critic"], out["loss_critic"])
    # a small step (first order): the clean-chunk DiT moves the last DDIM mean one for one
    opt = torch.optim.SGD(list(policy.parameters()) + list(critic.parameters()), lr=1e-4)
    before_v = critic(p, c).detach()
    opt.zero_grad()
    (out["loss_objective"] + out["loss_critic"]).backward()
    opt.step()
    with torch.no_grad():
        p2, c2 = policy.temporal_tokens(td)
        delta = chain_log_prob(policy.expert, p2, c2, chain, CFG) - chain["log_prob"]
    assert delta[:2].sum() > 0 and delta[2:].sum() < 0  # up for positive advantage, down for negative
    assert (
        (critic(p2, c2) - 1).abs() < (before_v - 1).abs()
    ).float().mean() >= 0.75  # critic moves to target


def test_exploring_rollout_stores_the_chain_and_the_memory_it_was_taken_with():
    policy = tiny_policy(True, vision={"image_size": 32})
    actor = DPPOActor(policy, CFG)
    env = TransformedEnv(
        envs.make("ShellGameTouch", num_envs=2, num_workers=0, image_size=32),
        Compose(*actor.env_transforms()),
    )
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        traj = env.rollout(4, actor)
    assert traj[DPPO_CHAIN_KEY, "log_prob"].shape == (2, 4, 2)
    flat = traj[:, 2].clone()  # step 2: its stored bank holds steps 0 and 1
    assert flat["memory", "perceptual_valid"].sum(-1).tolist() == [2, 2]
    with torch.no_grad():
        p, c = policy.temporal_tokens(flat)
        again = chain_log_prob(policy.expert, p, c, flat[DPPO_CHAIN_KEY], CFG)
    torch.testing.assert_close(again, flat[DPPO_CHAIN_KEY, "log_prob"], rtol=1e-4, atol=1e-3)
    assert DPPO_CHAIN_KEY not in policy.out_keys and DPPO_CHAIN_KEY in actor.out_keys  # the wrapper adds it


def test_the_actor_is_the_deterministic_policy_under_a_deterministic_exploration_type():
    policy = tiny_policy(True, vision={"image_size": 32})
    actor = DPPOActor(policy, CFG)
    images = torch.randint(
        0, 256, (2, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    td = obs(images, ["touch the cup"] * 2, [True] * 2).update(policy.initial_state((2,)))
    with torch.no_grad():
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            quiet = actor(td.clone())
        loud = actor(td.clone())  # no exploration type set: it explores, as in a collector
        plain = policy(td.clone())
    assert DPPO_CHAIN_KEY not in quiet.keys() and DPPO_CHAIN_KEY in loud.keys()
    torch.testing.assert_close(quiet["action"], plain["action"])
    assert not torch.allclose(loud["vla_action", "chunk"], plain["vla_action", "chunk"])


def test_the_ppo_ratio_is_dppos_per_entry_mean_and_the_joint_one_on_request():
    """A joint log-ratio of 0.02 over the 2 x 7 executed entries: inside the 0.01 clip per
    entry (ratio exp(0.02 / 14)), outside it jointly (ratio exp(0.02)); the KL is the joint
    one under both."""
    policy = tiny_policy(False)
    td, p, c, chain = _sampled(policy, 2)
    with torch.no_grad():
        exact = chain_log_prob(policy.expert, p, c, chain, CFG)
    td.set((DPPO_CHAIN_KEY, "log_prob"), exact - 0.02)
    td.set("advantage", torch.tensor([[1.0], [-2.0]]))
    td.set("value_target", torch.zeros(2, 1))
    kl = math.exp(0.02) - 1 - 0.02
    for kind, ratio, clipped in (("mean", math.exp(0.02 / 14), 0.0), ("sum", math.exp(0.02), 1.0)):
        cfg = DPPOConfig(finetune_steps=2, min_std=0.2, act_steps=2, log_ratio=kind)
        with torch.no_grad():
            out = DPPOLoss(policy, ValueHead(16, 32), cfg)(td)
        assert float(out["clip_fraction"]) == clipped
        assert abs(float(out["approx_kl"]) - kl) < 1e-5
        # -mean(min(r A, clip(r) A)) over the rows' advantages 1 and -2
        objective = -(min(ratio, 1.01) * 1.0 + ratio * -2.0) / 2
        assert abs(float(out["loss_objective"]) - objective) < 1e-5
    with pytest.raises(ValueError, match="log_ratio"):
        DPPOConfig(log_ratio="max")
