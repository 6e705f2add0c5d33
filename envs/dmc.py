"""dm-control suite tasks in the VLA schema, through TorchRL's dm-control wrapper.

``make_dmc("reacher-easy")`` gives a TorchRL env with the keys of the MuJoCo suite:
``("observation", "image")`` uint8 [3, H, W] (rendered fast: no shadow map, no
multisampling, one frame per step whatever the frame skip, none for a step that sets
``SKIP_RENDER_KEY``, as ``MacroAction`` does inside a macro action),
``("observation", "state")`` (the body's own positions and velocities, not the target),
``privileged`` (the simulator state, for oracles and critics), ``language_instruction``,
``success`` and ``score``. An episode succeeds, and ends, when the tip / mass is inside
the target at the end of a control step (``target_distance``: the geometry inside which
the task's own reward term is 1; a reward threshold would not do: point_mass's reward
also charges for any control, and a frame-skipped step sums the skipped frames'
rewards); it is truncated after ``max_steps`` control steps; ``score`` is 100 on
success. The reward stays dm-control's own.
"""

from __future__ import annotations

import numpy as np
import torch

try:
    import dm_env
    from dm_control.suite.wrappers import pixels
except ModuleNotFoundError as e:  # an optional extra
    raise ModuleNotFoundError(
        f'the dm-control tasks need dm-control ({e.name} is missing): pip install "mvla_rl[dmc]"'
    ) from e
from tensordict import NonTensorData, TensorDictBase
from torchrl.data import Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import (
    CatTensors,
    Compose,
    DMControlWrapper,
    DoubleToFloat,
    PermuteTransform,
    RenameTransform,
    StepCounter,
    Transform,
    TransformedEnv,
)

from envs.registry import DMC_MAX_STEPS, DMC_TASKS
from envs.torchrl_env import SEED_KEY, SKIP_RENDER_KEY

IMAGE_KEY = ("observation", "image")


def target_distance(domain: str, physics) -> tuple[float, float]:
    """(distance from the tip / mass to the target centre, the distance within which it is
    inside the target) of a dm-control ``physics``."""
    size = physics.named.model.geom_size
    if domain == "reacher":
        return float(physics.finger_to_target_dist()), float(size[["target", "finger"], 0].sum())
    if domain == "point_mass":
        return float(physics.mass_to_target_dist()), float(size["target", 0])
    raise KeyError(f"no target geometry for the dm-control domain {domain!r}")


class ActionRepeat(dm_env.Environment):
    """A dm-control env that holds each action for ``repeat`` control steps: rewards
    summed, discounts multiplied, stopping at the episode's last step (as TorchRL's
    ``frame_skip``); attributes (``task``, ``physics``) are the wrapped env's."""

    def __init__(self, env: dm_env.Environment, repeat: int):
        if repeat < 1:
            raise ValueError(f"frame_skip must be >= 1, got {repeat}")
        self._env, self.repeat = env, repeat

    def reset(self) -> dm_env.TimeStep:
        return self._env.reset()

    def step(self, action) -> dm_env.TimeStep:
        reward, discount = 0.0, 1.0
        for _ in range(self.repeat):
            step = self._env.step(action)
            reward += step.reward or 0.0
            discount *= 1.0 if step.discount is None else step.discount
            if step.last():
                break
        return step._replace(reward=reward, discount=discount)

    def observation_spec(self):
        return self._env.observation_spec()

    def action_spec(self):
        return self._env.action_spec()

    def reward_spec(self):
        return self._env.reward_spec()

    def discount_spec(self):
        return self._env.discount_spec()

    def __getattr__(self, name: str):
        return getattr(self._env, name)


class Frames(pixels.Wrapper):
    """dm-control's pixels wrapper that can leave a step unrendered: while ``skip`` is
    set, a step repeats the last frame (an env inside a macro action whose frame nobody
    reads; ``SkipRender`` renders it after all if the episode ends there)."""

    skip = False
    _frame = None

    def _add_pixel_observation(self, time_step: dm_env.TimeStep) -> dm_env.TimeStep:
        if self.skip and self._frame is not None:
            observation = type(time_step.observation)(time_step.observation)
            observation[self._observation_key] = self._frame
            return time_step._replace(observation=observation)
        time_step = super()._add_pixel_observation(time_step)
        self._frame = time_step.observation[self._observation_key]
        return time_step

    def render(self) -> torch.Tensor:
        """The current frame, uint8 [3, H, W]."""
        self._frame = self._env.physics.render(**self._render_kwargs)
        return torch.from_numpy(self._frame.copy()).permute(2, 0, 1)


class SkipRender(Transform):
    """Reads ``SKIP_RENDER_KEY`` (bool [*B, 1], a state key: false at reset and after
    each step) before a step: set, the step's frame is not rendered (``Frames.skip``)
    unless the step ends the episode. ``MacroAction`` sets it on all but the last step
    of a macro action, whose frames the policy never sees."""

    def __init__(self, frames: Frames):
        super().__init__()
        self.frames = frames

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        skip = tensordict.get(SKIP_RENDER_KEY, None)
        self.frames.skip = bool(skip.all()) if skip is not None else False
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.frames.skip and next_tensordict.get("done").any():
            next_tensordict.set(IMAGE_KEY, self.frames.render().to(next_tensordict.device))
        self.frames.skip = False
        return next_tensordict.set(SKIP_RENDER_KEY, self._false(next_tensordict))

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        self.frames.skip = False
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset.set(SKIP_RENDER_KEY, self._false(tensordict_reset))

    @staticmethod
    def _false(td: TensorDictBase) -> torch.Tensor:
        return torch.zeros((*td.batch_size, 1), dtype=torch.bool, device=td.device)

    def _flag_spec(self, spec: Composite) -> Categorical:
        return Categorical(2, (*spec.shape, 1), dtype=torch.bool, device=spec.device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[SKIP_RENDER_KEY] = self._flag_spec(observation_spec)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        state = input_spec["full_state_spec"]
        state[SKIP_RENDER_KEY] = self._flag_spec(state)
        return input_spec


def suite_env(wrapper):
    """The dm-control suite env (its ``task`` and ``physics``) inside a TorchRL wrapper."""
    env = wrapper._env
    while not hasattr(env, "task"):
        env = env._env
    return env


class EpisodeSeed(Transform):
    """Episode seeds for dm-control: the next of ``episode_seeds`` (one per reset) reseeds
    the task before the base env resets, so an episode's layout is a function of its
    seed, as in the MuJoCo suite (``TransformedEnv`` passes only state keys to a reset,
    so a reset TensorDict's ``episode_seed`` does not reach here: use the queue)."""

    def __init__(self, episode_seeds: list[int] | None = None):
        super().__init__()
        self.queue = list(episode_seeds or [])

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        seed = tensordict.get(SEED_KEY, None) if tensordict is not None else None
        if seed is None and self.queue:
            seed = self.queue.pop(0)
        if seed is not None:  # the task draws the layout from its RandomState at reset
            suite_env(self.parent.base_env).task._random = np.random.RandomState(int(seed) % 2**32)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


class TaskOutcome(Transform):
    """Instruction, success (inside the target: it ends the episode) and score (100 on success)."""

    def __init__(self, domain: str, instruction: str):
        super().__init__(in_keys=["reward"], out_keys=["success", "score", "language_instruction"])
        self.domain, self.instruction = domain, instruction

    def reached(self) -> bool:
        distance, radius = target_distance(self.domain, suite_env(self.parent.base_env).physics)
        return distance <= radius

    def _stamp(self, td: TensorDictBase, success: torch.Tensor) -> TensorDictBase:
        td.set("success", success)
        td.set("score", success.float() * 100.0)
        td.set("language_instruction", NonTensorData(self.instruction, batch_size=td.batch_size))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = (*tensordict_reset.batch_size, 1)
        return self._stamp(
            tensordict_reset, torch.zeros(shape, dtype=torch.bool, device=tensordict_reset.device)
        )

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get("reward")
        success = torch.full(reward.shape, self.reached(), dtype=torch.bool, device=reward.device)
        next_tensordict.set("terminated", next_tensordict.get("terminated") | success)
        next_tensordict.set("done", next_tensordict.get("done") | success)
        return self._stamp(next_tensordict, success)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        b, dev = observation_spec.shape, observation_spec.device
        observation_spec["success"] = Categorical(2, (*b, 1), dtype=torch.bool, device=dev)
        observation_spec["score"] = Unbounded((*b, 1), device=dev)
        observation_spec["language_instruction"] = NonTensor(
            shape=b, example_data=self.instruction, device=dev
        )
        return observation_spec


def make_dmc(
    task: str,
    image_size: int = 64,
    max_steps: int = DMC_MAX_STEPS,
    frame_skip: int = 2,
    seed: int | None = None,
    episode_seeds: list[int] | None = None,
):
    """A dm-control task (``DMC_TASKS``) from pixels with a language instruction, batch []."""
    if task not in DMC_TASKS:
        raise KeyError(f"unknown dm-control task {task!r}: choose from {sorted(DMC_TASKS)}")
    domain, name, state_keys, robot_keys, instruction = DMC_TASKS[task]
    from dm_control import suite

    raw = suite.load(domain, name, task_kwargs={"random": seed})
    quality = raw.physics.model.vis.quality  # read when the render context is made: set first
    quality.shadowsize, quality.offsamples = 0, 0  # the suite's defaults cost ~13 ms a frame

    # the frame skip sits below the pixels wrapper so that one frame is rendered per step
    # (TorchRL's frame_skip would render every skipped one); DMControlEnv would hand
    # render_kwargs to the task constructor (TorchRL 0.15), so the wrapper is built here
    frames = Frames(
        ActionRepeat(raw, frame_skip),
        pixels_only=False,
        render_kwargs={"width": image_size, "height": image_size, "camera_id": 0},
    )
    base = DMControlWrapper(frames)
    env = TransformedEnv(
        base,
        Compose(
            DoubleToFloat(),
            CatTensors(list(robot_keys), ("observation", "state"), del_keys=False, sort=False),
            CatTensors(list(state_keys), "privileged", del_keys=True, sort=False),
            PermuteTransform((-1, -3, -2), in_keys=["pixels"]),
            RenameTransform(["pixels"], [IMAGE_KEY]),
            EpisodeSeed(episode_seeds),
            TaskOutcome(domain, instruction),
            StepCounter(max_steps),
            SkipRender(frames),
        ),
    )
    return env
