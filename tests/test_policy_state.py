"""The policy's recurrent state the TorchRL way: primers TorchRL finds, auto-registration
that carries the memory, and a clear error (never a silently fresh bank) without it."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv, StepCounter, TensorDictPrimer, TransformedEnv
from torchrl.modules.utils import get_primers_from_module

import envs
from mvla_rl.rl import DPPOActor, DPPOConfig
from tests.policy_utils import obs, tiny_policy

TASK = "ShellGameTouch"


def _bare_env():
    return TransformedEnv(envs.make(TASK, image_size=32), StepCounter(max_steps=4))


def _images(b: int = 2) -> torch.Tensor:
    return torch.randint(
        0, 256, (b, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )


@pytest.mark.parametrize(
    ("sections", "roots"),
    [
        ({}, {"memory", "execution"}),
        ({"execution": {"mode": "open_loop", "open_loop_steps": 2}}, {"memory", "execution"}),
        ({"execution": {"mode": "chunk", "open_loop_steps": 2}}, {"memory"}),
    ],
)
def test_torchrl_finds_one_primer_with_the_whole_state(sections, roots):
    policy = tiny_policy(**sections)
    primer = get_primers_from_module(policy)
    assert isinstance(primer, TensorDictPrimer)  # the policy's, not one per part
    keys = set(primer.primers.keys(True, True))
    assert {k[0] for k in keys} == roots
    assert keys == set(policy.state_spec().keys(True, True))
    assert set(policy.memory.make_tensordict_primer().primers.keys(True, True)) == {
        k for k in keys if k[0] == "memory"
    }
    assert get_primers_from_module(DPPOActor(policy, DPPOConfig())).primers == primer.primers


def test_the_lstm_baseline_primer_holds_its_hidden_state_once():
    policy = tiny_policy(False, recurrent={"enabled": True, "hidden": 8})
    keys = set(get_primers_from_module(policy).primers.keys(True, True))
    assert {("lstm", "h"), ("lstm", "c")} <= keys
    assert not any(k[0] == "memory" for k in keys)


def test_a_call_without_the_state_is_a_clear_error_naming_the_keys_and_the_fix():
    policy = tiny_policy()
    td = obs(_images(), ["a", "b"], [True, True])
    with pytest.raises(KeyError, match=r"no recurrent state \['execution', 'memory'\].*env_transforms"):
        policy(td.clone())
    with pytest.raises(KeyError, match="auto_register_policy_transforms=True"):
        policy.temporal_tokens(td.clone())
    with policy.stateless():  # asked for explicitly: a fresh state, as at an episode start
        fresh = policy(td.clone())
    primed = policy(td.clone().update(policy.initial_state((2,))))
    torch.testing.assert_close(fresh["action"], primed["action"])
    torch.testing.assert_close(fresh["next", "memory", "perceptual"], primed["next", "memory", "perceptual"])
    with pytest.raises(KeyError, match="no recurrent state"):  # the context has ended
        policy(td.clone())


def test_a_rollout_without_the_transforms_raises():
    policy = tiny_policy()
    with pytest.raises(KeyError, match="no recurrent state"):
        _bare_env().rollout(3, policy)


def test_a_parallel_env_without_the_transforms_raises():
    policy = tiny_policy()
    env = ParallelEnv(2, functools.partial(envs.make, TASK, image_size=32), mp_start_method="spawn")
    try:
        with pytest.raises(KeyError, match="no recurrent state"):
            env.rollout(2, policy)
    finally:
        env.close()


def test_a_collector_without_the_transforms_raises():
    policy = tiny_policy()
    with pytest.raises(KeyError, match="no recurrent state"):  # on its first policy call
        collector = Collector(
            _bare_env(), policy, frames_per_batch=4, total_frames=4, auto_register_policy_transforms=False
        )
        next(iter(collector))


def test_a_multi_process_collector_without_the_transforms_raises():
    policy = tiny_policy()
    with pytest.raises(KeyError, match="no recurrent state"):  # the worker's error, with its message
        collector = MultiSyncCollector(
            [_bare_env, _bare_env],
            policy,
            frames_per_batch=8,
            total_frames=8,
            auto_register_policy_transforms=False,
        )
        try:
            next(iter(collector))
        finally:
            collector.shutdown()


def test_torchrls_auto_registration_carries_the_memory_with_no_extra_call():
    policy = tiny_policy()
    collector = Collector(
        _bare_env(), policy, frames_per_batch=10, total_frames=10, auto_register_policy_transforms=True
    )
    batch = next(iter(collector))
    collector.shutdown()
    steps = batch["memory", "step"].squeeze(-1).tolist()
    assert steps == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]  # carried, and cleared at each reset
    assert batch["memory", "perceptual_valid"].sum(-1).tolist() == steps
