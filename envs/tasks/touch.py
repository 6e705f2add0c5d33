"""Memory tasks where the answer is a touch: ShellGameTouch and RememberColor3/5/9.

A cue is shown, then hidden (moved out of view); afterwards every frame depends only
on the layout and the arm, never on the hidden target. Touching the wrong object ends
the episode. Score: 100 for the right touch.
"""

from __future__ import annotations

from typing import ClassVar

import mujoco
import numpy as np

from envs.base import Outcome, Task, hide, mocap_id
from envs.scene import rgba

TOUCH_RADIUS = 0.035  # horizontal distance from an object's centre that counts as a touch
TOUCH_HEIGHT = 0.03  # how far above the object's top the tool point may be


def touched(tool: np.ndarray, centres: np.ndarray, tops: np.ndarray) -> int:
    """Index of the object the tool point touches, or -1."""
    dxy = np.linalg.norm(centres[:, :2] - tool[:2], axis=1)
    hit = (dxy < TOUCH_RADIUS) & (tool[2] < tops + TOUCH_HEIGHT)
    return int(np.argmax(hit)) if hit.any() else -1


class ShellGameTouch(Task):
    """A ball under one of three cups, visible for 1-5 steps, then covered; ``DELAY`` steps
    later a green light at the table's front comes on: touch the ball's cup.

    The robot holds through the delay (a touch before the light fails), so at the first
    frame that asks for the answer the cue is ``DELAY + 1`` frames old, beyond an 8-frame
    stack, and neither the scene nor the arm shows it."""

    name = "ShellGameTouch"
    version = 1
    max_steps = 90
    kind = "memory"
    n_choices = 3  # cups
    chance = 1 / 3
    fields: ClassVar[dict[str, int]] = {"cue_on": 1, "go": 1, "target": 1, "target_pos": 3, "cups": 9}
    CUP_R, CUP_H = 0.04, 0.035  # radius, half height
    BALL_R = 0.02
    LIFT = 0.1
    DELAY = 8  # steps between the cover and the light
    LIGHT_AT, LIGHT_HALF = (0.0, 0.2, 0.005), (0.05, 0.025, 0.005)  # centre, half sizes
    INSTRUCTIONS = (
        "touch the cup that hides the ball",
        "find the ball and touch its cup",
        "touch the cup with the ball under it",
        "remember where the ball is and touch that cup",
    )

    @classmethod
    def objects_xml(cls) -> str:
        cups = "".join(
            f'<body name="cup{i}" mocap="true" pos="0 0 -1">'
            f'<geom type="cylinder" size="{cls.CUP_R} {cls.CUP_H}" rgba="0.75 0.3 0.1 1"/></body>'
            for i in range(3)
        )
        ball = (
            f'<body name="ball" mocap="true" pos="0 0 -1"><geom type="sphere" size="{cls.BALL_R}" '
            f'rgba="{rgba("blue")}" contype="0" conaffinity="0"/></body>'
        )
        size = " ".join(map(str, cls.LIGHT_HALF))
        light = (
            f'<body name="light" mocap="true" pos="0 0 -1"><geom type="box" size="{size}" '
            f'rgba="0.1 1 0.1 1" contype="0" conaffinity="0"/></body>'
        )
        return cups + ball + light

    def bind(self, model: mujoco.MjModel) -> None:
        self.cups = [mocap_id(model, f"cup{i}") for i in range(3)]
        self.ball = mocap_id(model, "ball")
        self.light = mocap_id(model, "light")

    def reset(self, model, data, rng) -> str:
        shift = rng.uniform(-0.05, 0.05)
        y = rng.uniform(0.0, 0.1)
        xs = shift + np.array([-0.14, 0.0, 0.14]) + rng.uniform(-0.015, 0.015, 3)
        self.centres = np.stack([xs, np.full(3, y), np.full(3, self.CUP_H)], axis=1)
        self.target = int(rng.integers(3))
        self.cue_len = int(rng.integers(1, 6))
        self.covered = False
        self.go = False
        for i, c in enumerate(self.cups):
            data.mocap_pos[c] = self.centres[i] + [0, 0, self.LIFT]
        data.mocap_pos[self.ball] = [xs[self.target], y, self.BALL_R]
        hide(data, self.light)
        return str(rng.choice(self.INSTRUCTIONS))

    def set_hidden(self, model, data, value: int) -> None:
        """Put the ball under cup ``value`` (before the cue ends)."""
        self.target = int(value)
        if not self.covered:
            data.mocap_pos[self.ball] = [
                self.centres[self.target, 0],
                self.centres[self.target, 1],
                self.BALL_R,
            ]

    def pre_step(self, model, data, t) -> None:
        if t == self.cue_len - 1:
            for i, c in enumerate(self.cups):
                data.mocap_pos[c] = self.centres[i]
            hide(data, self.ball)
            self.covered = True
        elif t == self.cue_len + self.DELAY - 1:
            data.mocap_pos[self.light] = self.LIGHT_AT
            self.go = True

    def evaluate(self, model, data, t, tool) -> Outcome:
        if not self.covered:
            return Outcome()
        hit = touched(tool, self.centres, self.centres[:, 2] + self.CUP_H)
        if hit < 0:
            return Outcome()
        ok = self.go and hit == self.target  # a touch before the light fails
        return Outcome(success=ok, failed=not ok, score=100.0 * ok)

    def privileged(self, model, data) -> np.ndarray:
        top = self.centres.copy()
        top[:, 2] += self.CUP_H
        return np.concatenate(
            [[float(not self.covered)], [float(self.go)], [self.target], top[self.target], top.ravel()]
        )


# Mikasa-Robo's palette: RememberColorN uses the first N (only which one is the cue varies)
PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (1.0, 0.0, 0.0),
    "lime": (0.0, 1.0, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "yellow": (1.0, 1.0, 0.0),
    "magenta": (1.0, 0.0, 1.0),
    "cyan": (0.0, 1.0, 1.0),
    "maroon": (0.5, 0.0, 0.0),
    "orange": (1.0, 0.5, 0.0),
    "teal": (0.0, 0.5, 0.5),
}


class RememberColor(Task):
    """Mikasa-Robo's RememberColor: a cube of one of the task's N colours alone at the table
    centre (the cue, ``CUE_STEPS`` frames), ``DELAY`` empty frames (the robot holds), then
    the N cubes in fixed slots shuffled per episode: touch the one of the cue's colour.

    At the first frame that shows the choices the cue is ``DELAY + 1`` frames old, beyond
    an 8-frame stack. Cubes are 8 cm wide: at least 4 px at 32 px."""

    version = 1
    kind = "memory"
    max_steps = 60
    n_choices: ClassVar[int]
    HALF = 0.04  # cube half size
    CUE_STEPS = 5  # frames that show the cue
    DELAY = 8  # empty frames between the cue and the choices
    CUE_AT = (0.0, 0.05)  # the cue's fixed place (x, y)
    JITTER = HALF / 4  # std of a slot's Gaussian jitter, clipped at two std
    INSTRUCTIONS = (
        "touch the cube with the colour you were shown",
        "remember the colour and touch the matching cube",
        "touch the cube that has the same colour as the first one",
        "find the cube of the shown colour and touch it",
    )

    @classmethod
    def palette(cls) -> tuple[str, ...]:
        return tuple(PALETTE)[: cls.n_choices]

    @classmethod
    def slot_centres(cls) -> np.ndarray:
        """The N fixed slots ``[N, 2]`` (x, y): a row of 3; 3 + 2 rows for 5; a 3 x 3 grid."""
        if cls.n_choices == 3:
            return np.stack([np.array([-0.14, 0.0, 0.14]), np.full(3, 0.05)], 1)
        if cls.n_choices == 5:
            return np.array([[-0.15, 0.15], [0.0, 0.15], [0.15, 0.15], [-0.075, -0.01], [0.075, -0.01]])
        xs, ys = np.array([-0.15, 0.0, 0.15]), np.array([-0.1, 0.04, 0.18])
        return np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)

    @classmethod
    def objects_xml(cls) -> str:
        h = cls.HALF
        return "".join(
            f'<body name="cube_{c}" mocap="true" pos="0 0 -1">'
            f'<geom type="box" size="{h} {h} {h}" rgba="{" ".join(map(str, PALETTE[c]))} 1"/></body>'
            for c in cls.palette()
        )

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        cls.fields = {"phase": 1, "target": 1, "target_pos": 3, "slots": 3 * cls.n_choices}

    def bind(self, model) -> None:
        self.cubes = [mocap_id(model, f"cube_{c}") for c in self.palette()]

    def reset(self, model, data, rng) -> str:
        n = self.n_choices
        jitter = np.clip(rng.normal(0.0, self.JITTER, (n, 2)), -2 * self.JITTER, 2 * self.JITTER)
        xy = self.slot_centres() + jitter
        self.slots = np.concatenate([xy, np.full((n, 1), self.HALF)], 1)
        self.colors = rng.permutation(n)  # palette index per slot
        self.target = int(rng.integers(n))  # slot index holding the cue's colour
        self.cue_len = self.CUE_STEPS
        self.delay = self.DELAY
        self.phase = 0
        for c in self.cubes:
            hide(data, c)
        data.mocap_pos[self.cubes[self.colors[self.target]]] = [*self.CUE_AT, self.HALF]
        return str(rng.choice(self.INSTRUCTIONS))

    def set_hidden(self, model, data, value: int) -> None:
        """Make slot ``value``'s colour the cued one (before the cue ends)."""
        old = self.cubes[self.colors[self.target]]
        self.target = int(value)
        if self.phase == 0:
            data.mocap_pos[self.cubes[self.colors[self.target]]] = data.mocap_pos[old].copy()
            hide(data, old)

    def pre_step(self, model, data, t) -> None:
        if t == self.cue_len - 1:
            hide(data, self.cubes[self.colors[self.target]])
            self.phase = 1
        elif t == self.cue_len + self.delay - 1:
            for slot, color in enumerate(self.colors):
                data.mocap_pos[self.cubes[color]] = self.slots[slot]
            self.phase = 2

    def evaluate(self, model, data, t, tool) -> Outcome:
        if self.phase < 2:
            return Outcome()
        hit = touched(tool, self.slots, self.slots[:, 2] + self.HALF)
        if hit < 0:
            return Outcome()
        ok = hit == self.target
        return Outcome(success=ok, failed=not ok, score=100.0 * ok)

    def privileged(self, model, data) -> np.ndarray:
        top = self.slots.copy()
        top[:, 2] += self.HALF
        shown = self.phase == 2
        target_pos = top[self.target] if shown else np.zeros(3)
        slots = top.ravel() if shown else np.zeros(top.size)
        return np.concatenate([[self.phase], [self.target], target_pos, slots])


class RememberColor3(RememberColor):
    name = "RememberColor3"
    n_choices = 3
    chance = 1 / 3


class RememberColor5(RememberColor):
    name = "RememberColor5"
    n_choices = 5
    chance = 1 / 5


class RememberColor9(RememberColor):
    name = "RememberColor9"
    n_choices = 9
    chance = 1 / 9
