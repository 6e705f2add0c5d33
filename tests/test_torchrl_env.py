"""The TorchRL env: specs, seeding, batching, partial resets, ParallelEnv."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data.vla import validate_vla_tensordict
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import MultiAction
from torchrl.envs.utils import check_env_specs, step_mdp

import envs
from envs.base import Outcome


@pytest.mark.parametrize("task", envs.TASKS)
def test_specs_single_and_batched(task):
    check_env_specs(envs.make(task))
    check_env_specs(envs.make(task, num_envs=3, num_workers=0))


def test_vla_schema_keys_and_types():
    env = envs.make("PickPlace", image_size=48, wrist_camera=True)
    td = env.rollout(3, envs.make_expert("PickPlace"))
    validate_vla_tensordict(td)
    assert td["observation", "image"].shape == (3, 3, 48, 48)
    assert td["observation", "image"].dtype == torch.uint8
    assert td["observation", "wrist_image"].shape == (3, 3, 48, 48)
    assert td["next", "success"].dtype == torch.bool and td["next", "score"].dtype == torch.float32
    assert "plate" in td[0]["language_instruction"]


def test_episode_seed_fixes_the_layout():
    env = envs.make("RememberColor9")
    a = env.reset(TensorDict({envs.SEED_KEY: torch.tensor(42)}, []))
    b = env.reset(TensorDict({envs.SEED_KEY: torch.tensor(43)}, []))
    c = env.reset(TensorDict({envs.SEED_KEY: torch.tensor(42)}, []))
    assert torch.equal(a["observation", "image"], c["observation", "image"])
    assert torch.equal(a["privileged"], c["privileged"])
    assert not torch.equal(a["privileged"], b["privileged"])


def test_set_seed_makes_rollouts_reproducible():
    def run(seed):
        env = envs.make("InterceptFast", num_envs=2, num_workers=0, seed=seed)
        return env.rollout(8, envs.make_expert("InterceptFast"), break_when_any_done=False)

    assert torch.equal(run(1)["observation", "image"], run(1)["observation", "image"])
    assert not torch.equal(run(1)["observation", "image"], run(2)["observation", "image"])


def test_batched_env_resets_only_finished_scenes():
    env = envs.make("InterceptFast", num_envs=2, num_workers=0, seed=0)
    traj = env.rollout(30, envs.make_expert("InterceptFast"), break_when_any_done=False)
    done = traj["next", "done"].squeeze(-1)
    assert done.sum(1).min() >= 2  # each scene finished and restarted several times
    steps = traj["privileged"][..., envs.task_class("InterceptFast").layout().slices["step"]].squeeze(-1)
    for i in range(2):
        ends = torch.nonzero(done[i]).squeeze(-1)
        after = ends[ends < 29] + 1
        assert (steps[i, after] == 0).all()  # a fresh episode starts after each end
        assert steps[i, ends[0]] == ends[0]  # and the other scene never disturbed this count


def test_nan_action_is_a_clear_error():
    env = envs.make("ShellGameTouch")
    td = env.reset()
    td["action"] = torch.full((7,), float("nan"))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(td)


def test_parallel_env_carries_instructions():
    env = envs.make("ShellGameTouch", num_envs=2, seed=0)
    try:
        check_env_specs(env)
        td = env.rollout(4, envs.make_expert("ShellGameTouch"))
        assert td.shape == (2, 4)
        text = td.get("language_instruction").tolist()
        assert all("cup" in s for row in text for s in row)
    finally:
        env.close()


def test_partial_step_moves_only_the_named_scenes():
    """MultiAction's ``_step`` mask (scenes done inside a macro action): the others wait."""
    env = envs.make("ShellGameTouch", num_envs=3, num_workers=0, seed=0)
    step = envs.task_class("ShellGameTouch").layout().slices["step"]
    td = env.reset()
    td["action"] = torch.zeros(3, 7)
    td["_step"] = torch.tensor([True, False, True])
    out = env.step(td)["next"]
    assert out["privileged"][:, step].squeeze(-1).tolist() == [1, 0, 1]
    assert torch.equal(out["observation", "image"][1], td["observation", "image"][1])
    assert out["reward"][1].item() == 0.0 and not out["done"][1].item()


def test_multi_action_runs_a_macro_action_and_stops_a_finished_scene():
    base = envs.make("ShellGameTouch", num_envs=2, num_workers=0, seed=0)
    step = envs.task_class("ShellGameTouch").layout().slices["step"]
    env = TransformedEnv(base, MultiAction(reward_aggregation="sum"))
    td = env.reset()
    td["action"] = torch.zeros(2, 4, 7)
    td = env.step(td)
    assert td["next", "privileged"][:, step].squeeze(-1).tolist() == [4, 4]  # four env steps, one call
    base.sims[0].outcome = Outcome(success=True)  # scene 0 ends at its next step
    td = step_mdp(td)
    td["action"] = torch.zeros(2, 4, 7)
    out = env.step(td)["next"]
    # scene 0 is done after its first step (no reward: its outcome was already final) and
    # skips the chunk's other three actions; scene 1 runs all four
    assert out["privileged"][:, step].squeeze(-1).tolist() == [5, 8]
    assert out["done"].squeeze(-1).tolist() == [True, False]
