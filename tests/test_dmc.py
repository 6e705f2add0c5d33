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
    assert traj["language_instruction"][0] == DMC_TASKS[task][-1]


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


def test_oracle_state_env_sees_what_the_pixel_env_calls_privileged_and_demos_record(tmp_path):
    from mvla_rl.baselines.sb3_oracle import OracleExpert, StateEnv, train_oracle
    from mvla_rl.data import DemoConfig, DemoDataset, collect_demos

    pixel = make_dmc("reacher-easy", image_size=32, episode_seeds=[7, 7, 8])
    td = pixel.reset()
    state, _ = StateEnv("reacher-easy").reset(seed=7)
    torch.testing.assert_close(td["privileged"], torch.as_tensor(state))  # same layout, same order
    torch.testing.assert_close(pixel.reset()["privileged"], td["privileged"])  # the seed fixes the layout
    assert not torch.allclose(pixel.reset()["privileged"], td["privileged"])  # another seed, another one

    oracle = train_oracle("reacher-easy", 200, tmp_path / "oracles" / "reacher-easy.zip")
    act = OracleExpert(oracle)(td.clone())["action"]
    assert act.shape == (2,) and act.abs().max() <= 1
    data = collect_demos(
        DemoConfig(
            tasks=["reacher-easy"],
            episodes=1,
            image_size=32,
            out_dir=str(tmp_path / "demos"),
            oracle_dir=str(tmp_path / "oracles"),
        ),
        progress=False,
    )
    frames = DemoDataset(data).frames
    assert frames["observation", "image"].shape[1:] == (3, 32, 32) and frames["action"].shape[-1] == 2
    assert frames["language_instruction"][0] == DMC_TASKS["reacher-easy"][-1]
