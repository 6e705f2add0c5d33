"""The task suite: experts succeed, hidden things are hidden, and the checkers pass."""

from __future__ import annotations

import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from tensordict import TensorDict

import envs
from envs.base import TaskSim, decode_instruction
from envs.experts import ExpertPolicy


def expert_success(task: str, seeds: list[int], memoryless: bool = False) -> list[bool]:
    """Roll the expert out on each seed in one batched TorchRL env."""
    env = envs.MvlaEnv(task, num_scenes=len(seeds))
    start = env.reset(TensorDict({envs.SEED_KEY: torch.tensor(seeds)}, [len(seeds)]))
    steps = envs.task_class(task).max_steps
    traj = env.rollout(
        steps,
        envs.make_expert(task, memoryless),
        auto_reset=False,
        tensordict=start,
        break_when_any_done=False,
    )
    # a scene that ends keeps being stepped; count success before its first end
    done = traj["next", "done"].squeeze(-1)
    first_end = torch.where(done.any(1), done.float().argmax(1), torch.full((len(seeds),), steps - 1))
    success = traj["next", "success"].squeeze(-1)
    return [bool(success[i, first_end[i]]) for i in range(len(seeds))]


def test_suite_lists_every_task_and_registers_gym_ids():
    assert len(envs.TASKS) == 12
    for name in envs.TASKS:
        assert envs.task_class(name).gym_id() in gym.registry
    assert "mvla/RememberColor3-v1" in gym.registry and "mvla/PickPlace-v0" in gym.registry
    with pytest.raises(gym.error.Error, match="RememberColor3-v1"):  # the old version names the new
        gym.make("mvla/RememberColor3-v0")


@pytest.mark.parametrize("task", envs.TASKS)
def test_expert_succeeds(task):
    assert all(expert_success(task, [101, 102, 103]))


def test_memoryless_expert_lands_near_chance():
    seeds = list(range(1000, 1030))
    assert all(expert_success("ShellGameTouch", seeds))
    rate = np.mean(expert_success("ShellGameTouch", seeds, memoryless=True))
    assert 0.1 < rate < 0.6  # chance is 1/3
    assert not any(expert_success("PushButtonsInOrder", seeds[:8], memoryless=True))


def _frames(task: str, seed: int, hidden, actions: np.ndarray) -> np.ndarray:
    sim = TaskSim(envs.task_class(task))
    sim.reset(seed)
    sim.task.set_hidden(sim.model, sim.data, hidden)
    mujoco.mj_forward(sim.model, sim.data)
    renderer = mujoco.Renderer(sim.model, 64, 64)

    def shot():
        renderer.update_scene(sim.data, camera="front")
        return renderer.render().copy()

    frames = [shot()]
    for a in actions:
        sim.step(a)
        frames.append(shot())
    renderer.close()
    return np.stack(frames)


def _expert_actions(task: str, seed: int, steps: int) -> np.ndarray:
    sim, policy = TaskSim(envs.task_class(task)), ExpertPolicy(envs.task_class(task))
    sim.reset(seed)
    actions = []
    for _ in range(steps):
        a = policy(torch.from_numpy(sim.privileged())).numpy()
        actions.append(a)
        sim.step(a)
    return np.stack(actions)


@pytest.mark.parametrize(
    ("task", "variants"),
    [("ShellGameTouch", [0, 1, 2]), ("RememberColor3", [0, 1, 2]), ("RememberColor9", [0, 4, 8])],
)
def test_memory_task_frames_after_cue_do_not_depend_on_target(task, variants):
    seed = 7
    actions = _expert_actions(task, seed, 12)
    sim = TaskSim(envs.task_class(task))
    sim.reset(seed)
    cue_len = sim.task.cue_len
    runs = [_frames(task, seed, v, actions) for v in variants]
    for other in runs[1:]:
        assert not np.array_equal(runs[0][0], other[0])  # the cue is visible and differs
        np.testing.assert_array_equal(runs[0][cue_len:], other[cue_len:])


@pytest.mark.parametrize("task", ["RememberColor3", "RememberColor5", "RememberColor9"])
def test_remember_color_is_mikasas(task):
    """A fixed palette (only the cue varies), the cue alone at one place, the choices in
    fixed slots (shuffled, jittered) after an empty delay, cubes >= 4 px wide at 32 px."""
    cls = envs.task_class(task)
    n = cls.n_choices
    mikasa = ("red", "lime", "blue", "yellow", "magenta", "cyan", "maroon", "orange", "teal")
    assert cls.palette() == mikasa[:n]
    sim = TaskSim(cls)
    expert = ExpertPolicy(cls)
    renderer = mujoco.Renderer(sim.model, 32, 32)

    def shot():
        mujoco.mj_forward(sim.model, sim.data)
        renderer.update_scene(sim.data, camera="front")
        return renderer.render().copy()

    cues, orders, widths = set(), set(), []
    for seed in range(40):
        sim.reset(seed)
        task = sim.task
        cue = task.cubes[task.colors[task.target]]
        np.testing.assert_allclose(sim.data.mocap_pos[cue], [*cls.CUE_AT, cls.HALF])
        assert [c for c in task.cubes if sim.data.mocap_pos[c][2] > 0] == [cue]  # the cue alone
        cues.add(int(task.colors[task.target]))
        orders.add(tuple(task.colors.tolist()))
        assert sorted(task.colors.tolist()) == list(range(n))  # every colour, once
        np.testing.assert_allclose(task.slots[:, :2], cls.slot_centres(), atol=2 * cls.JITTER + 1e-9)
        if seed >= 3:
            continue
        frames = [shot()]
        decision = cls.CUE_STEPS + cls.DELAY  # the first frame that shows the choices
        for _ in range(decision):
            sim.step(expert(torch.from_numpy(sim.privileged())).numpy())
            frames.append(shot())
        assert task.phase == 2 and decision - (cls.CUE_STEPS - 1) >= 9  # the cue is >= 9 frames old
        empty = frames[cls.CUE_STEPS + 1 : decision]  # (the first one: the arm settling)
        assert all(np.array_equal(f, empty[0]) for f in empty)  # the delay shows nothing new
        assert not any(np.array_equal(frames[decision], f) for f in empty)
        for slot in range(n):  # each cube's width in pixels: hide it, count the columns that change
            body = task.cubes[task.colors[slot]]
            pos = sim.data.mocap_pos[body].copy()
            sim.data.mocap_pos[body] = (2.5, 2.5, -1.0)
            without = shot()
            sim.data.mocap_pos[body] = pos
            changed = np.abs(shot().astype(int) - without.astype(int)).sum(-1) > 30
            widths.append(int(changed.any(0).sum()))
    renderer.close()
    assert len(cues) == n and len(orders) > 1
    assert min(widths) >= 4, widths


def test_shell_game_holds_through_its_delay_and_a_touch_before_the_light_fails():
    from envs.experts import touch

    cls = envs.task_class("ShellGameTouch")
    layout = cls.layout()
    sim, expert = TaskSim(cls), ExpertPolicy(cls)
    sim.reset(3)
    decision = sim.task.cue_len + cls.DELAY  # the first frame with the light on
    tools = []
    for t in range(decision + 1):
        priv = torch.from_numpy(sim.privileged())
        assert bool(layout.get(priv, "go") > 0.5) == (t >= decision)
        tools.append(sim.tool())
        sim.step(expert(priv).numpy())
    assert decision - (sim.task.cue_len - 1) >= 9  # the cue is >= 9 frames old at the decision
    np.testing.assert_allclose(tools[sim.task.cue_len + 1], tools[decision], atol=2e-3)  # held still
    sim.reset(3)  # straight for the right cup, not waiting for the light: a failure
    for _ in range(40):
        priv = torch.from_numpy(sim.privileged())
        if not sim.task.covered:
            sim.step(expert(priv).numpy())
            continue
        sim.step(touch(layout, priv, layout.get(priv, "target_pos")).clamp(-1, 1).numpy())
        if sim.outcome.failed or sim.outcome.success:
            break
    assert sim.outcome.failed and not sim.outcome.success and not sim.task.go


def test_pressed_buttons_look_as_before():
    seed = 3
    actions = _expert_actions("PushButtonsInOrder", seed, 30)
    a = _frames("PushButtonsInOrder", seed, [0, 1, 2], actions)
    b = _frames("PushButtonsInOrder", seed, [2, 0, 1], actions)
    np.testing.assert_array_equal(a, b)


def test_button_progress_is_counted_and_a_wrong_press_ends_the_episode():
    sim = TaskSim(envs.task_class("PushButtonsInOrder"))
    sim.reset(3)
    actions = _expert_actions("PushButtonsInOrder", 3, 40)
    scores = []
    for a in actions:
        _, term, _ = sim.step(a)
        scores.append(sim.outcome.score)
        if term:
            break
    assert sim.outcome.success and sorted(set(scores)) == [0.0, 30.0, 60.0, 100.0]
    sim.reset(3)
    sim.task.set_hidden(
        sim.model, sim.data, sim.task.order[::-1].copy()
    )  # the expert's first press is now wrong
    for a in actions:
        _, term, _ = sim.step(a)
        if term:
            break
    assert sim.outcome.failed and not sim.outcome.success and sim.outcome.score == 0.0


def test_one_intercept_frame_does_not_give_the_velocity():
    zero = np.zeros((2, 7))
    slow = _frames("InterceptMedium", 5, (0.05, -0.3), zero)
    fast = _frames("InterceptMedium", 5, (-0.1, -0.7), zero)
    np.testing.assert_array_equal(slow[0], fast[0])
    assert not np.array_equal(slow[2], fast[2])


def test_doing_nothing_never_succeeds():
    for task in ("ShellGameTouch", "InterceptFast", "ConveyorPickHigh", "PickPlace"):
        sim = TaskSim(envs.task_class(task))
        for seed in range(3):
            sim.reset(seed)
            while not any(sim.step(np.zeros(7))[1:]):
                pass
            assert not sim.outcome.success


@pytest.mark.parametrize("task", envs.TASKS)
def test_gymnasium_and_sb3_checkers_pass(task):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gym_id = envs.task_class(task).gym_id()
        gym_check_env(gym.make(gym_id).unwrapped, skip_render_check=False)
        sb3_check_env(gym.make(gym_id, instruction_format="bytes").unwrapped)


def test_gym_env_observation_and_bytes_instruction():
    env = gym.make("mvla/RememberColor5-v1", image_size=32, wrist_camera=True)
    obs, info = env.reset(seed=0)
    assert obs["image"].shape == (32, 32, 3) and obs["wrist_image"].shape == (32, 32, 3)
    assert isinstance(obs["instruction"], str) and "colour" in obs["instruction"]
    assert set(info) == {"success", "score", "privileged"}
    assert info["success"] is False and info["score"] == 0.0
    assert "privileged" not in obs  # the hidden answer is never an observation
    sim = env.unwrapped.sim
    np.testing.assert_array_equal(info["privileged"], sim.privileged())
    text = obs["instruction"]
    env2 = gym.make("mvla/RememberColor5-v1", instruction_format="bytes")
    obs2, _ = env2.reset(seed=0)
    assert decode_instruction(obs2["instruction"]) == text
    np.testing.assert_array_equal(obs["state"], obs2["state"])


def test_state_gives_the_commanded_position_that_leads_the_moving_hand():
    env = gym.make("mvla/ShellGameTouch-v1", image_size=32)
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs["state"][7:], obs["state"][:3], atol=1e-3)  # at rest: hand = command
    action = np.zeros(7, np.float32)
    action[0] = 1.0  # +5 cm on the command
    obs2, *_ = env.step(action)
    assert abs(obs2["state"][7] - obs["state"][7] - 0.05) < 1e-4  # the command moved 5 cm ...
    assert 0.0 < obs2["state"][0] - obs["state"][0] < 0.05  # ... the hand less: it lags


def test_gripper_holds_objects_by_contact():
    """The cube rises with the fingers only while they squeeze it."""
    task = envs.task_class("PickPlace")
    sim, policy = TaskSim(task), ExpertPolicy(task)
    sim.reset(11)
    lifted = False
    for _ in range(task.max_steps):
        _, term, _ = sim.step(policy(torch.from_numpy(sim.privileged())).numpy())
        lifted |= sim.task.grasped
        if term:
            break
    assert lifted and sim.outcome.success
    cube_z = sim.layout.get(sim.privileged(), "obj_pos")[2]
    assert cube_z < 0.04  # released onto the plate, resting


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (np.full(7, np.nan), "non-finite"),
        (np.full(7, 1.5), "outside the action space"),
        (np.zeros(6), "shape"),
    ],
)
def test_bad_actions_are_clear_errors(action, match):
    env = gym.make("mvla/ShellGameTouch-v1")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.unwrapped.step(action)


def test_unknown_task_and_bad_image_size_are_clear_errors():
    with pytest.raises(KeyError, match="unknown task 'Nope'.*ShellGameTouch"):
        envs.make("Nope")
    with pytest.raises(ValueError, match="image_size=300 cannot be rendered"):
        envs.make("ShellGameTouch", image_size=300)
    with pytest.raises(ValueError, match="image_size=8"):
        gym.make("mvla/ShellGameTouch-v1", image_size=8)


def test_sb3_multi_input_policy_sees_only_image_state_and_instruction():
    """A learner built from the gymnasium observation space cannot read the hidden answer."""
    from stable_baselines3 import PPO

    env = gym.make("mvla/ShellGameTouch-v1", instruction_format="bytes")
    model = PPO("MultiInputPolicy", env, n_steps=8, batch_size=8, device="cpu")
    assert set(model.policy.features_extractor.extractors) == {"image", "state", "instruction"}
    obs, info = env.reset(seed=0)
    assert set(obs) == {"image", "state", "instruction"} and "privileged" in info
