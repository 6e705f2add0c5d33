"""The RL reference of the benchmark: stable-baselines3 PPO from pixels with frame stacking.

One policy per task (SB3's ``CnnPolicy`` reads no instruction), trained on the task's
reward for a stated wall-clock budget, evaluated on the same held-out layout seeds as
the VLA policies (``options={"episode_seed": s}``).
"""

from __future__ import annotations

import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from mvla_rl.evaluation.stats import wilson_interval

try:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, NatureCNN
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecTransposeImage
except ModuleNotFoundError as e:  # an optional extra
    raise ModuleNotFoundError('the stable-baselines3 baselines need it: pip install "mvla_rl[sb3]"') from e


class ImageOnly(gym.ObservationWrapper):
    """The front-camera image [H, W, 3] as the whole observation."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.observation_space = env.observation_space["image"]

    def observation(self, observation):
        return observation["image"]


def _make(task: str, image_size: int):
    import envs  # registers the gymnasium ids

    gym_id = envs.task_class(task).gym_id()
    return ImageOnly(gym.make(gym_id, image_size=image_size, instruction_format="bytes"))


def vec_env(task: str, n: int, image_size: int, frames: int, seed: int):
    venv = DummyVecEnv([lambda: _make(task, image_size) for _ in range(n)])
    venv.seed(seed)
    return VecTransposeImage(VecFrameStack(venv, frames, channels_order="last"))


class SmallImageCNN(BaseFeaturesExtractor):
    """NatureCNN's layout for images under 36 px, which its 8x8 / 4 and 4x4 / 2 kernels do not
    fit: three 3x3 convs (stride 2, 2, 1, 32-64-64 channels), then a linear layer."""

    def __init__(self, observation_space: gym.spaces.Box, features_dim: int = 512):
        super().__init__(observation_space, features_dim)
        self.cnn = torch.nn.Sequential(
            torch.nn.Conv2d(observation_space.shape[0], 32, 3, stride=2, padding=1),
            torch.nn.ReLU(),
            torch.nn.Conv2d(32, 64, 3, stride=2, padding=1),
            torch.nn.ReLU(),
            torch.nn.Conv2d(64, 64, 3, stride=1, padding=1),
            torch.nn.ReLU(),
            torch.nn.Flatten(),
        )
        with torch.no_grad():
            n = self.cnn(torch.as_tensor(observation_space.sample()[None]).float()).shape[1]
        self.linear = torch.nn.Sequential(torch.nn.Linear(n, features_dim), torch.nn.ReLU())

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(observations))


class WallClock(BaseCallback):
    def __init__(self, seconds: float):
        super().__init__()
        self.deadline = time.perf_counter() + seconds

    def _on_step(self) -> bool:
        return time.perf_counter() < self.deadline


def train_ppo(
    task: str, minutes: float, out: Path, image_size: int = 64, frames: int = 4, envs: int = 8, seed: int = 0
) -> dict:
    """PPO on ``task`` for ``minutes``; saves ``out/ppo.zip``. Returns what it did."""
    out.mkdir(parents=True, exist_ok=True)
    venv = vec_env(task, envs, image_size, frames, seed)
    extractor = NatureCNN if image_size >= 36 else SmallImageCNN
    model = PPO(
        "CnnPolicy",
        venv,
        n_steps=128,
        batch_size=256,
        n_epochs=4,
        learning_rate=2.5e-4,
        seed=seed,
        verbose=0,
        policy_kwargs={"features_extractor_class": extractor},
    )
    start = time.perf_counter()
    model.learn(total_timesteps=10**9, callback=WallClock(minutes * 60))
    model.save(out / "ppo.zip")
    venv.close()
    return {"train_minutes": (time.perf_counter() - start) / 60, "timesteps": int(model.num_timesteps)}


def evaluate_ppo(
    model_path: Path, task: str, seeds: list[int], image_size: int = 64, frames: int = 4
) -> dict:
    """Success rate (95% Wilson CI) and mean final score over the layout ``seeds``."""
    model = PPO.load(model_path, device="cpu")
    venv = vec_env(task, 1, image_size, frames, 0)
    wins, scores = [], []
    for s in seeds:
        venv.venv.venv.set_options({"episode_seed": s})  # the layout of the next reset
        obs = venv.reset()
        done, info = False, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, dones, infos = venv.step(action)
            done, info = bool(dones[0]), infos[0]
        wins.append(bool(info["success"]))
        scores.append(float(info["score"]))
    venv.close()
    lo, hi = wilson_interval(sum(wins), len(wins))
    return {
        "success": float(np.mean(wins)),
        "ci95": [lo, hi],
        "episodes": len(wins),
        "score": float(np.mean(scores)),
    }
