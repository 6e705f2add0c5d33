"""dm-control suite tasks in the VLA schema, through TorchRL's dm-control wrapper.

``make_dmc("reacher-easy")`` gives a TorchRL env with the keys of the MuJoCo suite:
``("observation", "image")`` uint8 [3, H, W] (rendered fast: no shadow map, no
multisampling), ``("observation", "state")`` (the body's own positions and velocities,
not the target), ``privileged`` (the simulator state, for oracles and critics),
``language_instruction``, ``success`` and ``score``. An episode succeeds, and ends, when
the tip / mass is inside the target at the end of a control step (``target_distance``:
the geometry inside which the task's own reward term is 1; a reward threshold would not
do: point_mass's reward also charges for any control, and TorchRL sums the rewards of the
skipped frames); it is truncated after ``max_steps`` control steps; ``score`` is 100 on
success. The reward stays dm-control's own.
"""

from __future__ import annotations

import numpy as np
import torch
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

from envs.torchrl_env import SEED_KEY

DMC_TASKS = {  # name: (domain, task, privileged keys, robot-state keys, instruction)
    "reacher-easy": (
        "reacher",
        "easy",
        ("position", "to_target", "velocity"),
        ("position", "velocity"),
        "reach the red target with the arm's tip",
    ),
    "point_mass-easy": (
        "point_mass",
        "easy",
        ("position", "velocity"),
        ("position", "velocity"),
        "move the point mass into the target",
    ),
}


DMC_MAX_STEPS = 100  # control steps per episode (frame skip 2)


def target_distance(domain: str, physics) -> tuple[float, float]:
    """(distance from the tip / mass to the target centre, the distance within which it is
    inside the target) of a dm-control ``physics``."""
    size = physics.named.model.geom_size
    if domain == "reacher":
        return float(physics.finger_to_target_dist()), float(size[["target", "finger"], 0].sum())
    if domain == "point_mass":
        return float(physics.mass_to_target_dist()), float(size["target", 0])
    raise KeyError(f"no target geometry for the dm-control domain {domain!r}")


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

    # DMControlEnv would hand render_kwargs to the task constructor (TorchRL 0.15), so the
    # suite env is loaded here and wrapped by DMControlWrapper, DMControlEnv's base class
    raw = suite.load(domain, name, task_kwargs={"random": seed})
    base = DMControlWrapper(
        raw,
        from_pixels=True,
        pixels_only=False,
        frame_skip=frame_skip,
        render_kwargs={"width": image_size, "height": image_size},
    )
    quality = base._env.physics.model.vis.quality  # the suite's defaults cost ~28 ms a frame
    quality.shadowsize, quality.offsamples = 0, 0
    env = TransformedEnv(
        base,
        Compose(
            DoubleToFloat(),
            CatTensors(list(robot_keys), ("observation", "state"), del_keys=False, sort=False),
            CatTensors(list(state_keys), "privileged", del_keys=True, sort=False),
            PermuteTransform((-1, -3, -2), in_keys=["pixels"]),
            RenameTransform(["pixels"], [("observation", "image")]),
            EpisodeSeed(episode_seeds),
            TaskOutcome(domain, instruction),
            StepCounter(max_steps),
        ),
    )
    return env
