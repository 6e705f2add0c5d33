"""The task table: name -> Task class."""

from __future__ import annotations

from envs.base import Task
from envs.tasks.buttons import PushButtonsInOrder
from envs.tasks.intercept import InterceptFast, InterceptMedium, InterceptSlow
from envs.tasks.pick import ConveyorPickHigh, ConveyorPickLow, ConveyorPickMid, PickPlace
from envs.tasks.touch import RememberColor3, RememberColor5, RememberColor9, ShellGameTouch

_ALL: tuple[type[Task], ...] = (
    ShellGameTouch,
    RememberColor3,
    RememberColor5,
    RememberColor9,
    PushButtonsInOrder,
    InterceptSlow,
    InterceptMedium,
    InterceptFast,
    ConveyorPickLow,
    ConveyorPickMid,
    ConveyorPickHigh,
    PickPlace,
)
REGISTRY: dict[str, type[Task]] = {t.name: t for t in _ALL}
TASKS: tuple[str, ...] = tuple(REGISTRY)

# the dm-control tasks (envs.dmc, the optional "dmc" extra)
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


def task_class(name: str) -> type[Task]:
    """The Task class for ``name``; a KeyError lists the known names."""
    if name not in REGISTRY:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return REGISTRY[name]


def max_steps(name: str) -> int:
    """Control steps per episode of a suite task or a dm-control task (``envs.dmc``)."""
    return DMC_MAX_STEPS if name in DMC_TASKS else task_class(name).max_steps


def is_dmc(name: str) -> bool:
    return name in DMC_TASKS
