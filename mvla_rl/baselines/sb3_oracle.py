"""A stable-baselines3 oracle for dm-control tasks: SAC on the simulator state.

``StateEnv`` is a gymnasium view of the same task, frame skip and episode rules as
``envs.dmc.make_dmc`` (reaching the target is success and ends the episode), observing
the state vector in the order of that env's ``privileged`` key, so the trained oracle
acts in the pixel env from ``privileged`` (``OracleExpert``) while demos record the
pixels. The oracle learns from a shaped reward by default (1 on success minus the
distance to the target at every step): the tasks' own rewards are sparse (reacher's is 1
inside the target, 0 elsewhere), and an oracle only has to be good, not to be a fair
RL baseline.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from envs.dmc import target_distance
from mvla_rl.baselines.sb3_ppo import WallClock

try:
    from stable_baselines3 import SAC
except ModuleNotFoundError as e:  # an optional extra
    raise ModuleNotFoundError('the stable-baselines3 baselines need it: pip install "mvla_rl[sb3]"') from e

REWARDS = ("shaped", "task")


class StateEnv(gym.Env):
    def __init__(
        self,
        task: str,
        frame_skip: int = 2,
        max_steps: int | None = None,
        seed: int | None = None,
        reward: str = "shaped",
    ):
        from dm_control import suite

        from envs.dmc import DMC_MAX_STEPS, DMC_TASKS

        if reward not in REWARDS:
            raise ValueError(f"unknown oracle reward {reward!r}: use one of {REWARDS}")
        domain, name, self.keys, _, _ = DMC_TASKS[task]
        self.domain, self.reward = domain, reward
        self.env = suite.load(domain, name, task_kwargs={"random": seed})
        self.frame_skip, self.max_steps = frame_skip, max_steps or DMC_MAX_STEPS
        spec = self.env.action_spec()
        self.action_space = gym.spaces.Box(spec.minimum.astype(np.float32), spec.maximum.astype(np.float32))
        size = sum(int(np.prod(self.env.observation_spec()[k].shape)) or 1 for k in self.keys)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)

    def _obs(self, ts) -> np.ndarray:
        return np.concatenate([np.asarray(ts.observation[k], np.float32).ravel() for k in self.keys])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.task._random = np.random.RandomState(seed % 2**32)
        self.t = 0
        return self._obs(self.env.reset()), {}

    def step(self, action):
        reward = 0.0
        for _ in range(self.frame_skip):
            ts = self.env.step(action)
            reward += float(ts.reward or 0.0)
        self.t += 1
        distance, radius = target_distance(self.domain, self.env.physics)
        success = distance <= radius
        if self.reward == "shaped":
            reward = float(success) - distance
        return self._obs(ts), reward, success, self.t >= self.max_steps and not success, {"success": success}


def train_oracle(
    task: str, steps: int, path: Path, minutes: float = 0.0, seed: int = 0, reward: str = "shaped"
) -> Path:
    """SAC on the state for ``steps`` env steps (or ``minutes``) with ``reward`` (shaped:
    1 on success minus the distance to the target; task: dm-control's); saved to ``path``."""
    env = StateEnv(task, seed=seed, reward=reward)
    model = SAC("MlpPolicy", env, learning_starts=500, seed=seed, verbose=0)
    callback = WallClock(minutes * 60) if minutes else None
    model.learn(total_timesteps=steps, callback=callback)
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return path


class _SACActor(nn.Module):
    def __init__(self, model: SAC):
        super().__init__()
        self.model = model

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        action, _ = self.model.predict(state.detach().cpu().numpy(), deterministic=True)
        return torch.as_tensor(action, dtype=torch.float32, device=state.device)


def OracleExpert(path: str | Path) -> TensorDictModule:
    """The saved oracle as a TensorDict policy: ``privileged`` -> ``action``."""
    return TensorDictModule(
        _SACActor(SAC.load(path, device="cpu")), in_keys=["privileged"], out_keys=["action"]
    )
