"""Where a policy's grasps fail on a pick task: approach, height, gripper, against the expert.

A ConveyorPick or PickPlace episode scores only once a cube is lifted in the closed
gripper, so a policy that never grasps scores 0 whether it never came near the cube or
came near and never closed. ``grasp_report`` tells these apart from an episode's trace
(the privileged state the policy never sees, and the actions it sent): how close the
tool came to the cube the expert is after (``obj_pos``) before the first grasp, how high
above it, where the gripper was first commanded shut, and how far the actions were from
the scripted expert's on the same states.
"""

from __future__ import annotations

import numpy as np
import torch

import envs
from envs.experts import ExpertPolicy

REACH_CM = 2.0  # the fingers close around a 4 cm cube whose centre is within ~2 cm of the tool's


def grasp_report(task: str, privileged: np.ndarray, action: np.ndarray, score: np.ndarray) -> dict:
    """One episode of ``task``: ``privileged`` [T, P] before each step, ``action`` [T, A] sent
    then, ``score`` [T] (or [T, 1]) after it. Distances in cm, up to the first step that scored (a grasp)
    or the episode's end. ``first_close``: the step of the first command to close and where the
    tool was then (None if none). ``move_error``: mean |policy - expert| of the 3 translation entries
    (actions in [-1, 1]); ``grip_agreement``: the share of steps whose gripper command has
    the expert's sign."""
    task_cls = envs.task_class(task)
    layout = task_cls.layout()
    if "obj_pos" not in layout.fields:
        raise ValueError(f"grasp_report needs a pick task (obj_pos in its privileged state); {task} has none")
    if not len(privileged) == len(action) == len(score) > 0:
        raise ValueError(
            f"one step per row: privileged {len(privileged)}, action {len(action)}, score {len(score)} rows"
        )
    score = np.asarray(score).reshape(len(score))  # [T] or [T, 1]
    expert = ExpertPolicy(task_cls)(torch.as_tensor(privileged, dtype=torch.float32)).numpy()
    scored = np.flatnonzero(score > 0)
    before = slice(0, int(scored[0]) + 1 if len(scored) else len(score))
    tool, obj = layout.get(privileged, "tool")[before], layout.get(privileged, "obj_pos")[before]
    xy = 100 * np.linalg.norm(tool[:, :2] - obj[:, :2], axis=1)
    dz = 100 * (tool[:, 2] - obj[:, 2])
    closes = np.flatnonzero(action[before, -1] > 0)
    first = int(closes[0]) if len(closes) else None
    k = int(xy.argmin())
    return {
        "steps": len(score),
        "score": float(score[-1]),
        "grasped": bool(len(scored)),
        "closest_xy_cm": float(xy[k]),
        "height_at_closest_cm": float(dz[k]),
        "steps_in_reach": int(((xy < REACH_CM) & (np.abs(dz) < REACH_CM)).sum()),
        "close_commands": len(closes),
        "first_close": None
        if first is None
        else {"step": first, "xy_cm": float(xy[first]), "height_cm": float(dz[first])},
        "move_error": float(np.abs(action[:, :3] - expert[:, :3]).mean()),
        "grip_agreement": float((np.sign(action[:, -1]) == np.sign(expert[:, -1])).mean()),
    }


def summarise(reports: list[dict]) -> dict:
    """Means over episodes, and the share of episodes that grasped, came within reach of the
    cube and commanded a close."""
    mean = {
        k: float(np.mean([r[k] for r in reports]))
        for k in ("score", "closest_xy_cm", "height_at_closest_cm", "move_error", "grip_agreement")
    }
    return {
        "episodes": len(reports),
        **mean,
        "grasped": float(np.mean([r["grasped"] for r in reports])),
        "came_within_reach": float(np.mean([r["steps_in_reach"] > 0 for r in reports])),
        "commanded_close": float(np.mean([r["close_commands"] > 0 for r in reports])),
    }
