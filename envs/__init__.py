"""The mvla MuJoCo task suite: memory- and imagination-dependent tabletop tasks.

``TASKS`` names every task; ``make(task, num_envs=...)`` gives a TorchRL env that
speaks the ``torchrl.data.vla`` schema; ``make_expert(task)`` gives the scripted
expert as a TensorDictModule; ``gymnasium.make("mvla/<Task>-v<version>")`` gives the
gymnasium env (``task_class(task).gym_id()``).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")  # Mesa: rasterise in the calling thread

import functools  # noqa: E402

import gymnasium as gym  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402
from torchrl.envs import EnvBase  # noqa: E402

from envs.base import Task, TaskEnv  # noqa: E402
from envs.experts import expert_module  # noqa: E402
from envs.registry import TASKS, is_dmc, max_steps, task_class  # noqa: E402
from envs.scene import check_image_size  # noqa: E402
from envs.torchrl_env import SEED_KEY, CheckedParallelEnv, MvlaEnv  # noqa: E402

__all__ = [
    "TASKS",
    "make",
    "make_expert",
    "make_gym",
    "task_class",
    "max_steps",
    "is_dmc",
    "MvlaEnv",
    "TaskEnv",
    "Task",
    "SEED_KEY",
]


def make(
    task: str,
    num_envs: int = 1,
    image_size: int = 64,
    wrist_camera: bool = False,
    num_workers: int | None = None,
    seed: int | None = None,
) -> EnvBase:
    """A TorchRL env of ``task``.

    ``num_envs == 1``: one scene, batch ``[]``. ``num_envs > 1``: a ``ParallelEnv``
    over ``num_workers`` processes (default: one per env), each stepping
    ``num_envs // num_workers`` scenes (batch ``[num_workers]`` or
    ``[num_workers, per_worker]``). ``num_workers=0`` steps all scenes in this
    process (batch ``[num_envs]``), the fastest choice per core.
    """
    task_class(task)
    check_image_size(image_size)
    if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    if num_workers is not None and (
        not isinstance(num_workers, int) or isinstance(num_workers, bool) or num_workers < 0
    ):
        raise ValueError(f"num_workers must be None or an int >= 0, got {num_workers!r}")
    kwargs = {"task": task, "image_size": image_size, "wrist_camera": wrist_camera}
    if num_envs == 1:
        return MvlaEnv(**kwargs, seed=seed)
    if num_workers == 0:
        return MvlaEnv(**kwargs, num_scenes=num_envs, seed=seed)
    workers = num_workers or num_envs
    if num_envs % workers:
        raise ValueError(f"num_envs={num_envs} is not a multiple of num_workers={workers}")
    per_worker = num_envs // workers
    create = functools.partial(MvlaEnv, **kwargs, num_scenes=per_worker if per_worker > 1 else None)
    env = CheckedParallelEnv(workers, create, mp_start_method="spawn")
    if seed is not None:
        env.set_seed(seed)
    return env


def make_expert(task: str, memoryless: bool = False) -> TensorDictModule:
    """The scripted expert of ``task``: reads ``"privileged"``, writes ``"action"``."""
    return expert_module(task_class(task), memoryless=memoryless)


def make_gym(task: str, **kwargs) -> TaskEnv:
    return TaskEnv(task_class(task), **kwargs)


for _name in TASKS:
    if task_class(_name).gym_id() not in gym.registry:
        gym.register(
            id=task_class(_name).gym_id(),
            entry_point="envs:make_gym",
            kwargs={"task": _name},
            max_episode_steps=None,
        )
