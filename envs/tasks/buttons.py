"""PushButtonsInOrder: press three coloured buttons in the order the instruction gives.

A pressed button looks exactly as before, and the expert returns to the same home
pose after every press, so progress is visible only in memory. Score: 30 per correct
press, +10 when all three are right; a wrong press ends the episode.
"""

from __future__ import annotations

import itertools
from typing import ClassVar

import numpy as np

from envs.base import Outcome, Task, mocap_id
from envs.scene import rgba

PRESS_RADIUS = 0.03
PRESS_HEIGHT = 0.04  # tool point below this (metres) over a button presses it
RELEASE_HEIGHT = 0.07
HOME_RADIUS = 0.025


class PushButtonsInOrder(Task):
    name = "PushButtonsInOrder"
    max_steps = 110
    kind = "memory"
    chance = 1 / 27
    home = (0.0, -0.15, 0.15, 0.0, 0.0, 0.0)
    home_gap = 0.0
    COLORS = ("red", "green", "blue")
    RADIUS, HALF_H = 0.03, 0.008
    fields: ClassVar[dict[str, int]] = {
        "progress": 1,
        "homed": 1,
        "next_pos": 3,
        "first_pos": 3,
        "home_pos": 3,
    }
    TEMPLATES = (
        "press the {} button, then the {} button, then the {} button",
        "push {}, then {}, then {}",
        "press the buttons in this order: {}, {}, {}",
        "first press {}, next {}, and last {}",
    )

    @classmethod
    def objects_xml(cls) -> str:
        return "".join(
            f'<body name="button_{c}" mocap="true" pos="0 0 -1">'
            f'<geom type="cylinder" size="{cls.RADIUS} {cls.HALF_H}" rgba="{rgba(c)}"/>'
            f'<geom type="cylinder" size="{cls.RADIUS + 0.008} 0.002" pos="0 0 {-cls.HALF_H + 0.002}" '
            f'rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/></body>'
            for c in cls.COLORS
        )

    @classmethod
    def instructions(cls) -> tuple[str, ...]:
        return tuple(t.format(*order) for t in cls.TEMPLATES for order in itertools.permutations(cls.COLORS))

    def bind(self, model) -> None:
        self.buttons = [mocap_id(model, f"button_{c}") for c in self.COLORS]

    def reset(self, model, data, rng) -> str:
        while True:
            xy = np.stack([rng.uniform(-0.2, 0.2, 3), rng.uniform(-0.02, 0.2, 3)], 1)
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(3)
            if d.min() > 0.12:
                break
        self.centres = np.concatenate([xy, np.full((3, 1), self.HALF_H)], 1)
        self.order = rng.permutation(3)
        self.progress = 0
        self.pressing = -1  # button the tool is currently on (edge-triggered presses)
        self.homed = True
        self.score = 0.0
        for i, b in enumerate(self.buttons):
            data.mocap_pos[b] = self.centres[i]
        names = [self.COLORS[i] for i in self.order]
        return str(rng.choice(self.TEMPLATES)).format(*names)

    def set_hidden(self, model, data, value) -> None:
        """Change the order to press the buttons in (a permutation of 0, 1, 2)."""
        self.order = np.asarray(value, dtype=int)

    def evaluate(self, model, data, t, tool) -> Outcome:
        home = np.array(self.home[:3])
        if np.linalg.norm(tool - home) < HOME_RADIUS:
            self.homed = True
        dxy = np.linalg.norm(self.centres[:, :2] - tool[:2], axis=1)
        on = np.flatnonzero((dxy < PRESS_RADIUS) & (tool[2] < PRESS_HEIGHT))
        if self.pressing >= 0 and (tool[2] > RELEASE_HEIGHT or dxy[self.pressing] > 2 * PRESS_RADIUS):
            self.pressing = -1
        if self.pressing < 0 and on.size:
            self.pressing = int(on[0])
            self.homed = False
            if self.pressing != self.order[self.progress]:
                return Outcome(failed=True, score=self.score)
            self.progress += 1
            self.score += 30.0 + 10.0 * (self.progress == 3)
        return Outcome(success=self.progress == 3, score=self.score)

    def privileged(self, model, data) -> np.ndarray:
        nxt = self.centres[self.order[min(self.progress, 2)]]
        first = self.centres[self.order[0]]
        return np.concatenate([[self.progress, float(self.homed)], nxt, first, np.array(self.home[:3])])
