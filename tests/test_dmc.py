"""dm-control tasks in the VLA schema (through TorchRL's dm-control wrapper)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import envs  # noqa: F401  (MUJOCO_GL before torchrl imports mujoco)
from envs.dmc import DMC_TASKS, TaskOutcome, make_dmc


@pytest.mark.parametrize("task", sorted(DMC_TASKS))
def test_dmc_tasks_pass_the_spec_checks_and_give_vla_keys(task):
    env = make_dmc(task, image_size=32, max_steps=5, seed=0)
    check_env_specs(env)
    traj = env.rollout(10)
    assert traj.shape[0] == 5 and traj["next", "truncated"][-1].item()  # max_steps
    img = traj["observation", "image"]
    assert img.dtype == torch.uint8 and img.shape[1:] == (3, 32, 32) and img.float().std() > 1
    assert traj["language_instruction"][0] == DMC_TASKS[task][3]


def test_reaching_the_target_is_success_and_ends_the_episode():
    t = TaskOutcome("reach")
    nxt = TensorDict(
        {
            "reward": torch.tensor([[1.0], [0.3]]),
            "terminated": torch.zeros(2, 1, dtype=torch.bool),
            "done": torch.zeros(2, 1, dtype=torch.bool),
        },
        [2],
    )
    out = t._step(TensorDict({}, [2]), nxt)
    assert out["success"].squeeze(-1).tolist() == [True, False]
    assert out["terminated"].squeeze(-1).tolist() == [True, False]
    assert out["score"].squeeze(-1).tolist() == [100.0, 0.0]
