"""Scripted experts: batched torch functions of the privileged state.

An expert is stateless: every phase it needs (cue shown, progress, holding) is read
from the privileged vector, so one ``TensorDictModule`` serves any batch of scenes.
``memoryless=True`` gives the variant that forgets the cue: it uses the hidden target
only while the cue is visible (when the expert waits), so afterwards it guesses.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor

from envs.base import Layout, Task
from envs.robot import POS_SCALE, ROT_SCALE
from envs.tasks.buttons import PushButtonsInOrder
from envs.tasks.intercept import BALL_R, Intercept
from envs.tasks.pick import HALF, HELD_GAP, ConveyorPick, PickPlace
from envs.tasks.touch import RememberColor, ShellGameTouch

OPEN, CLOSE = -1.0, 1.0
# bumped when an expert or the recorded observation changes: part of a demo dataset's identity
EXPERT_VERSION = 3


def reach(layout: Layout, priv: Tensor, goal: Tensor, gripper: Tensor | float) -> Tensor:
    """Action that moves the commanded tool position to ``goal`` [B, 3], level wrist."""
    cmd = layout.get(priv, "cmd")
    rpy = layout.get(priv, "rpy")
    move = ((goal - cmd) / POS_SCALE).clamp(-1, 1)
    rot = (-rpy / ROT_SCALE).clamp(-1, 1)
    grip = torch.as_tensor(gripper, dtype=priv.dtype).expand(*priv.shape[:-1], 1)
    return torch.cat([move, rot, grip], -1)


def hold(layout: Layout, priv: Tensor, gripper: Tensor | float) -> Tensor:
    return reach(layout, priv, layout.get(priv, "cmd"), gripper)


def touch(layout: Layout, priv: Tensor, top: Tensor) -> Tensor:
    """Come down onto ``top`` (an object's top centre) along a cone: 6 cm above it while
    more than 3 cm away, lower the closer, 5 mm above it when over the centre. The height
    is a smooth function of the offset (a policy that imitates it from pixels, a little
    off, still lands on the top; an align-then-descend switch would need the offset to
    the millimetre) and the tool never drops below the top, so it never meets the rim."""
    tool = layout.get(priv, "tool")
    off = (tool[..., :2] - top[..., :2]).norm(dim=-1, keepdim=True)
    z = top[..., 2:] + 0.005 + (2.0 * off - 0.005).clamp(0.0, 0.055)
    return reach(layout, priv, torch.cat([top[..., :2], z], -1), OPEN)


def shell_game(layout: Layout, priv: Tensor, memoryless: bool) -> Tensor:
    go = layout.get(priv, "go") > 0.5  # held through the cue and the delay
    top = layout.get(priv, "target_pos")
    if memoryless:
        top = layout.get(priv, "cups")[..., :3]
    return torch.where(go, touch(layout, priv, top), hold(layout, priv, OPEN))


def remember_color(layout: Layout, priv: Tensor, memoryless: bool) -> Tensor:
    shown = layout.get(priv, "phase") > 1.5
    top = layout.get(priv, "target_pos")
    if memoryless:
        top = layout.get(priv, "slots")[..., :3]
    return torch.where(shown, touch(layout, priv, top), hold(layout, priv, OPEN))


def push_buttons(layout: Layout, priv: Tensor, memoryless: bool) -> Tensor:
    homed = layout.get(priv, "homed") > 0.5
    button = layout.get(priv, "first_pos" if memoryless else "next_pos")
    tool = layout.get(priv, "tool")
    aligned = (tool[..., :2] - button[..., :2]).norm(dim=-1, keepdim=True) < 0.01
    z = torch.where(aligned, torch.full_like(aligned, 0.02, dtype=priv.dtype), button[..., 2:] + 0.07)
    press = reach(layout, priv, torch.cat([button[..., :2], z], -1), CLOSE)
    go_home = reach(layout, priv, layout.get(priv, "home_pos"), CLOSE)
    return torch.where(homed, press, go_home)


def intercept(layout: Layout, priv: Tensor, memoryless: bool) -> Tensor:
    pos, vel = layout.get(priv, "ball_pos"), layout.get(priv, "ball_vel")
    zone_y = layout.get(priv, "zone_y")
    vy = vel[..., 1:2]
    incoming = vy < -0.01
    time = (zone_y + 0.01 - pos[..., 1:2]) / torch.where(incoming, vy, -torch.ones_like(vy))
    x = (pos[..., :1] + vel[..., :1] * time.clamp(min=0)).clamp(-0.3, 0.3)
    goal = torch.cat([x, zone_y, torch.full_like(x, BALL_R)], -1)
    return torch.where(incoming, reach(layout, priv, goal, CLOSE), hold(layout, priv, CLOSE))


def pick_and_place(layout: Layout, priv: Tensor, memoryless: bool) -> Tensor:
    """Approach (leading a moving object), grasp, carry above the goal, lower, release."""
    tool, gap = layout.get(priv, "tool"), layout.get(priv, "gap")
    obj, vel = layout.get(priv, "obj_pos"), layout.get(priv, "obj_vel")
    place, placed = layout.get(priv, "place_pos"), layout.get(priv, "placed") > 0.5
    near = (tool[..., :2] - obj[..., :2]).norm(dim=-1, keepdim=True) < 0.02
    level = (tool[..., 2:] - obj[..., 2:]).abs() < 0.02
    holding = (gap < HELD_GAP) & (gap > 2 * HALF - 0.012) & near & level

    lead = obj[..., :2] + vel[..., :2] * 0.15
    aligned = (tool[..., :2] - lead).norm(dim=-1, keepdim=True) < 0.012
    low = (tool[..., 2:] - obj[..., 2:]).abs() < 0.008
    z = torch.where(aligned, obj[..., 2:], obj[..., 2:] + 0.07)
    grip = torch.where(aligned & low, CLOSE, OPEN)
    wait = torch.stack([lead[..., 0].clamp(-0.2, 0.38), lead[..., 1]], -1)  # in view, reachable
    approach = reach(layout, priv, torch.cat([wait, z], -1), grip)

    over = (tool[..., :2] - place[..., :2]).norm(dim=-1, keepdim=True) < 0.015
    z = torch.where(over, place[..., 2:] + 0.02, torch.maximum(place[..., 2:] + 0.1, tool[..., 2:]))
    release = over & (tool[..., 2:] < place[..., 2:] + 0.03)
    carry = reach(layout, priv, torch.cat([place[..., :2], z], -1), torch.where(release, OPEN, CLOSE))

    up = tool.clone()
    up[..., 2] = 0.15
    done = reach(layout, priv, up, OPEN)
    return torch.where(placed, done, torch.where(holding, carry, approach))


_EXPERTS: dict[type[Task], Callable[[Layout, Tensor, bool], Tensor]] = {
    ShellGameTouch: shell_game,
    RememberColor: remember_color,
    PushButtonsInOrder: push_buttons,
    Intercept: intercept,
    PickPlace: pick_and_place,
    ConveyorPick: pick_and_place,
}


class ExpertPolicy(torch.nn.Module):
    """``privileged [*B, P] -> action [*B, 7]`` for one task."""

    def __init__(self, task_cls: type[Task], memoryless: bool = False):
        super().__init__()
        self.layout = task_cls.layout()
        self.memoryless = memoryless
        self.fn = next(fn for base, fn in _EXPERTS.items() if issubclass(task_cls, base))

    def forward(self, privileged: Tensor) -> Tensor:
        if privileged.shape[-1] != self.layout.size:
            raise ValueError(
                f"privileged state has {privileged.shape[-1]} values, this task's expert "
                f"expects {self.layout.size}"
            )
        return self.fn(self.layout, privileged, self.memoryless).clamp(-1, 1).to(privileged.dtype)


def expert_module(task_cls: type[Task], memoryless: bool = False) -> TensorDictModule:
    """The expert as a TensorDictModule reading ``"privileged"``, writing ``"action"``."""
    return TensorDictModule(ExpertPolicy(task_cls, memoryless), in_keys=["privileged"], out_keys=["action"])
