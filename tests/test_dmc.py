"""dm-control tasks in the VLA schema (through TorchRL's dm-control wrapper)."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs.utils import check_env_specs, step_mdp

import envs  # noqa: F401  (MUJOCO_GL before torchrl imports mujoco)
from envs.dmc import DMC_TASKS, make_dmc, suite_env, target_distance
from mvla_rl.rl import rl_reward
from tests.recipe_runner import run_recipe


@pytest.mark.parametrize("task", sorted(DMC_TASKS))
def test_dmc_tasks_pass_the_spec_checks_and_give_vla_keys(task):
    env = make_dmc(task, image_size=32, max_steps=5, seed=0)
    check_env_specs(env)
    traj = env.rollout(10)
    assert traj.shape[0] == 5 and traj["next", "truncated"][-1].item()  # max_steps
    img = traj["observation", "image"]
    assert img.dtype == torch.uint8 and img.shape[1:] == (3, 32, 32) and img.float().std() > 1
    assert traj["language_instruction"][0] == DMC_TASKS[task][-1]


@pytest.mark.parametrize("task", sorted(DMC_TASKS))
def test_reaching_the_target_is_success_and_ends_the_episode(task):
    """Inside the target is success, whatever the reward: point_mass's reward is below 1
    whenever the control is not exactly zero (here 0.98), and a frame-skipped step sums the
    frames' rewards (one frame per step here, so that the sum cannot reach 1 instead)."""
    env = make_dmc(task, image_size=32, seed=0, frame_skip=1)
    physics = suite_env(env.base_env).physics
    domain = DMC_TASKS[task][0]
    zero = torch.zeros(env.action_spec.shape)
    td = env.reset()
    distance, radius = target_distance(domain, physics)
    assert distance > radius  # a layout starts outside the target
    td = env.step(td.set("action", zero))
    out = td["next"]
    assert not out["success"].item() and not out["terminated"].item() and out["score"].item() == 0.0
    tip = "finger" if domain == "reacher" else "pointmass"
    physics.named.model.geom_pos["target", :2] = physics.named.data.geom_xpos[tip, :2]  # target under the tip
    out = env.step(step_mdp(td).set("action", torch.full_like(zero, 0.3)))["next"]
    assert target_distance(domain, physics)[0] <= target_distance(domain, physics)[1]
    assert out["success"].item() and out["terminated"].item() and out["done"].item()
    if domain == "point_mass":
        assert out["reward"].item() < 1.0  # the control cost
    assert out["score"].item() == 100.0


def test_the_rl_success_reward_is_zero_beside_the_point_mass_target_where_its_own_reward_pays():
    """point_mass's own reward is dense: beside the target (1.5 radii from its centre) it
    pays about half a point per step. Success ends the episode, so RL on that reward
    learns to hover there; the fine-tuning reward ``success`` is the success flag."""
    env = make_dmc("point_mass-easy", image_size=32, seed=0, frame_skip=1)
    physics = suite_env(env.base_env).physics
    zero = torch.zeros(env.action_spec.shape)
    td = env.reset()
    radius = target_distance("point_mass", physics)[1]
    mass = physics.named.data.geom_xpos["pointmass", :2]
    physics.named.model.geom_pos["target", :2] = mass + [1.5 * radius, 0]
    td = env.step(td.set("action", zero))
    assert not td["next", "success"].item() and td["next", "reward"].item() > 0.3
    assert rl_reward(td, "success").item() == 0.0
    assert rl_reward(td, "env").item() == td["next", "reward"].item()
    physics.named.model.geom_pos["target", :2] = physics.named.data.geom_xpos["pointmass", :2]
    td = env.step(step_mdp(td).set("action", zero))
    assert td["next", "success"].item() and rl_reward(td, "success").item() == 1.0
    assert rl_reward(td, "shaped").item() == 2.0  # success + the score's gain of 100 / 100
    with pytest.raises(ValueError, match="unknown reward 'dense'"):
        rl_reward(td, "dense")


def test_a_step_renders_one_fast_frame_after_all_its_skipped_control_steps(monkeypatch):
    """The frame skip runs below the renderer: 3 control steps, then one frame of the
    final state, drawn by a context made without a shadow map or multisampling (a
    suite default costs ~13 ms a frame in software GL; TorchRL's own frame_skip would
    also render each skipped step)."""
    env = make_dmc("reacher-easy", image_size=16, frame_skip=3, seed=0)
    physics = suite_env(env.base_env).physics
    context = physics.contexts.mujoco.ptr
    assert (context.shadowSize, context.offSamples) == (0, 0)
    td = env.reset()
    frames, render = [], physics.render
    monkeypatch.setattr(physics, "render", lambda *a, **k: frames.append(render(*a, **k)) or frames[-1])
    start = physics.data.time
    out = env.step(td.set("action", torch.full(env.action_spec.shape, 0.5)))["next"]
    assert len(frames) == 1
    assert physics.data.time == pytest.approx(start + 3 * suite_env(env.base_env).control_timestep())
    expected = torch.from_numpy(render(16, 16, camera_id=0).copy()).permute(2, 0, 1)
    assert torch.equal(out["observation", "image"], expected)


def test_a_macro_action_renders_its_last_frame_and_the_frame_that_ends_an_episode():
    """``MacroAction`` marks every step of a macro action but the last; the dm-control env
    then renders one frame per macro action, of the final state, except that a scene
    whose episode ends inside one (here truncated after 2 of the 3 steps) renders its
    final frame there."""
    from torchrl.envs import SerialEnv, TransformedEnv

    from mvla_rl.action import MacroAction

    factories = [functools.partial(make_dmc, "reacher-easy", 16, n, seed=0) for n in (2, 100)]
    env = TransformedEnv(SerialEnv(2, factories), MacroAction())
    td = env.reset()
    scenes = [suite_env(e.base_env) for e in env.base_env._envs]
    frames = [[], []]
    for scene, out in zip(scenes, frames, strict=True):
        render = scene.physics.render
        scene.physics.render = lambda *a, _r=render, _o=out, **k: _o.append(_r(*a, **k)) or _o[-1]
    macro = torch.full((2, 3, env.base_env.action_spec.shape[-1]), 0.5)
    out = env.step(td.set("action", macro))["next"]
    assert [len(f) for f in frames] == [1, 1]
    assert out["truncated"][:, 0].tolist() == [True, False]
    step = scenes[0].control_timestep() * 2  # frame skip 2
    assert [scene.physics.data.time for scene in scenes] == pytest.approx([2 * step, 3 * step])
    for i, scene in enumerate(scenes):
        now = torch.from_numpy(scene.physics.render(16, 16, camera_id=0).copy()).permute(2, 0, 1)
        assert torch.equal(out["observation", "image"][i], now)
    assert not out["skip_render"].any()  # the next step renders unless told otherwise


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


def test_the_oracle_recipe_refuses_a_task_without_a_sac_budget_before_training(tmp_path):
    err = run_recipe(
        "dmc_oracle_demos.py",
        ["tasks=[reacher-easy]", "~oracle_steps.reacher-easy", f"oracle_dir={tmp_path}"],
        check=False,
    )
    assert "oracle_steps has no entry for 'reacher-easy'" in err
    assert not any(tmp_path.iterdir())  # nothing trained or written
