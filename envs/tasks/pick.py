"""Grasp-and-place tasks: PickPlace and ConveyorPickLow / Mid / High.

Objects are free bodies held by finger contact and friction. PickPlace: pick the
named cube among distractors and set it on the plate (score 50 for the grasp, 50 for
the placement). ConveyorPick: cubes arrive one after another on a belt; grasp each
and drop it into the box (10 per grasp and 10 per placement, per cube).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from envs.base import Outcome, Task, free_qpos, mocap_id
from envs.scene import HIDDEN, rgba

HALF = 0.02  # cube half size
LIFTED = 0.035  # a cube this far above its resting height counts as grasped
HELD_GAP = 2 * HALF + 0.006


class PickPlace(Task):
    name = "PickPlace"
    kind = "general"
    max_steps = 80
    home = (0.0, -0.2, 0.2, 0.0, 0.0, 0.0)
    COLORS = ("red", "green", "blue", "yellow")
    SHOWN = 3
    PLATE_R = 0.06
    fields: ClassVar[dict[str, int]] = {
        "obj_pos": 3,
        "obj_vel": 3,
        "place_pos": 3,
        "placed": 1,
    }
    TEMPLATES = (
        "put the {} block on the plate",
        "pick up the {} cube and place it on the plate",
        "move the {} block onto the plate",
        "place the {} cube on the plate",
    )

    @classmethod
    def instructions(cls) -> tuple[str, ...]:
        return tuple(t.format(c) for t in cls.TEMPLATES for c in cls.COLORS)

    @classmethod
    def objects_xml(cls) -> str:
        cubes = "".join(
            f'<body name="obj_{c}" pos="{2 + i} 2 {HALF}"><freejoint/>'
            f'<geom type="box" size="{HALF} {HALF} {HALF}" mass="0.05" rgba="{rgba(c)}" '
            f'friction="1.2 0.02 0.001" condim="4"/></body>'
            for i, c in enumerate(cls.COLORS)
        )
        plate = (
            f'<body name="plate" mocap="true" pos="0 0 -1"><geom type="cylinder" '
            f'size="{cls.PLATE_R} 0.004" rgba="0.95 0.95 0.95 1"/></body>'
        )
        return cubes + plate

    def bind(self, model) -> None:
        self.adr = [free_qpos(model, f"obj_{c}") for c in self.COLORS]
        self.plate = mocap_id(model, "plate")

    def reset(self, model, data, rng) -> str:
        while True:
            xy = np.stack(
                [rng.uniform(-0.2, 0.2, self.SHOWN + 1), rng.uniform(-0.1, 0.18, self.SHOWN + 1)], 1
            )
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(xy))
            if d.min() > 0.1:
                break
        shown = rng.permutation(len(self.COLORS))[: self.SHOWN]
        for k, (qa, _) in enumerate(self.adr):
            if k in shown:
                pos = [*xy[int(np.flatnonzero(shown == k)[0])], HALF]
            else:
                pos = [HIDDEN[0] + k, HIDDEN[1], HALF]
            yaw = rng.uniform(-0.3, 0.3)
            data.qpos[qa : qa + 7] = [*pos, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        self.target = int(shown[rng.integers(self.SHOWN)])
        self.place = np.array([*xy[-1], 0.008])
        data.mocap_pos[self.plate] = [*xy[-1], 0.004]
        self.grasped = False
        self.placed = False
        return str(rng.choice(self.TEMPLATES)).format(self.COLORS[self.target])

    def evaluate(self, model, data, t, tool) -> Outcome:
        qa, va = self.adr[self.target]
        pos = data.qpos[qa : qa + 3]
        gap = data.qpos[model.joint("finger_l").qposadr[0]] + data.qpos[model.joint("finger_r").qposadr[0]]
        if pos[2] > HALF + LIFTED and gap < HELD_GAP:
            self.grasped = True
        on_plate = np.linalg.norm(pos[:2] - self.place[:2]) < self.PLATE_R - 0.01 and pos[2] < 0.05
        speed = np.linalg.norm(data.qvel[va : va + 3])
        if self.grasped and on_plate and gap > HELD_GAP and speed < 0.05:
            self.placed = True
        score = 50.0 * self.grasped + 50.0 * self.placed
        return Outcome(success=self.placed, score=score)

    def privileged(self, model, data) -> np.ndarray:
        qa, va = self.adr[self.target]
        return np.concatenate(
            [data.qpos[qa : qa + 3], data.qvel[va : va + 3], self.place, [float(self.placed)]]
        )


class ConveyorPick(Task):
    kind = "imagination"
    belt_speed: ClassVar[float]
    N = 3
    BELT_Y = 0.1
    BELT_TOP = 0.02
    BOX_IN = 0.06  # inner half size of the box
    home = (0.0, 0.0, 0.15, 0.0, 0.0, 0.0)
    COLORS = ("red", "blue", "yellow")
    fields: ClassVar[dict[str, int]] = {
        "obj_pos": 3,
        "obj_vel": 3,
        "place_pos": 3,
        "placed": 1,
        "belt": 1,
    }
    INSTRUCTIONS = (
        "pick the cubes from the conveyor and put them in the box",
        "grab each cube on the belt and drop it into the box",
        "move every cube from the moving belt into the box",
        "take the cubes off the conveyor and place them in the box",
    )

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        # the last cube reaches the grasp line x = -0.2 after (0.3 + 2 gap) / v seconds,
        # then needs ~30 steps to be placed
        cls.max_steps = int(10 * (0.3 + (cls.N - 1) * cls.gap()) / cls.belt_speed) + 50

    @classmethod
    def gap(cls) -> float:
        return 3.2 * cls.belt_speed + 0.1  # ~32 control steps between arrivals

    @classmethod
    def objects_xml(cls) -> str:
        cubes = "".join(
            f'<body name="obj{i}" pos="{-1 - i} 2 {HALF}"><freejoint/>'
            f'<geom type="box" size="{HALF} {HALF} {HALF}" mass="0.05" rgba="{rgba(c)}" '
            f'friction="1.2 0.02 0.001" condim="4"/></body>'
            for i, c in enumerate(cls.COLORS)
        )
        belt = (
            f'<geom name="belt" type="box" size="1.6 0.06 {cls.BELT_TOP / 2}" '
            f'pos="-0.9 {cls.BELT_Y} {cls.BELT_TOP / 2}" rgba="0.15 0.15 0.17 1" priority="1" '
            f'friction="0 0 0"/>'
        )
        wall = 'rgba="0.35 0.55 0.8 1"'
        b = cls.BOX_IN
        box = (
            f'<body name="box" mocap="true" pos="0 0 -1">'
            f'<geom type="box" size="{b + 0.01} {b + 0.01} 0.003" pos="0 0 0.003" {wall}/>'
            f'<geom type="box" size="0.005 {b + 0.01} 0.02" pos="{b + 0.005} 0 0.02" {wall}/>'
            f'<geom type="box" size="0.005 {b + 0.01} 0.02" pos="{-b - 0.005} 0 0.02" {wall}/>'
            f'<geom type="box" size="{b + 0.01} 0.005 0.02" pos="0 {b + 0.005} 0.02" {wall}/>'
            f'<geom type="box" size="{b + 0.01} 0.005 0.02" pos="0 {-b - 0.005} 0.02" {wall}/>'
            f"</body>"
        )
        return cubes + belt + box

    def bind(self, model) -> None:
        self.adr = [free_qpos(model, f"obj{i}") for i in range(self.N)]
        self.box = mocap_id(model, "box")
        self.fingers = [model.joint(f).qposadr[0] for f in ("finger_l", "finger_r")]

    def reset(self, model, data, rng) -> str:
        x0 = -0.45 - rng.uniform(0.0, 0.05)
        gaps = self.gap() + rng.uniform(-0.03, 0.03, self.N)
        gaps[0] = 0.0
        xs = x0 - np.cumsum(gaps)
        for (qa, _), x in zip(self.adr, xs, strict=True):
            data.qpos[qa : qa + 7] = [
                x,
                self.BELT_Y + rng.uniform(-0.01, 0.01),
                self.BELT_TOP + HALF,
                1,
                0,
                0,
                0,
            ]
        self.box_pos = np.array([rng.uniform(-0.15, 0.15), -0.15 + rng.uniform(-0.03, 0.03), 0.0])
        data.mocap_pos[self.box] = self.box_pos
        self.grasped = np.zeros(self.N, bool)
        self.placed = np.zeros(self.N, bool)
        return str(rng.choice(self.INSTRUCTIONS))

    def _on_belt(self, pos: np.ndarray) -> bool:
        return abs(pos[1] - self.BELT_Y) < 0.06 and pos[2] < self.BELT_TOP + HALF + 0.005 and pos[0] < 0.7

    def pre_step(self, model, data, t) -> None:
        for qa, va in self.adr:
            if self._on_belt(data.qpos[qa : qa + 3]):
                data.qvel[va : va + 6] = [self.belt_speed, 0, 0, 0, 0, 0]

    def evaluate(self, model, data, t, tool) -> Outcome:
        gap = data.qpos[self.fingers].sum()
        for i, (qa, _) in enumerate(self.adr):
            pos = data.qpos[qa : qa + 3]
            if pos[2] > self.BELT_TOP + HALF + LIFTED and gap < HELD_GAP:
                self.grasped[i] = True
            inside = np.all(np.abs(pos[:2] - self.box_pos[:2]) < self.BOX_IN) and pos[2] < 0.07
            if self.grasped[i] and inside and gap > HELD_GAP:
                self.placed[i] = True
        score = 10.0 * (self.grasped.sum() + self.placed.sum())
        missed = any(data.qpos[qa] > 0.42 and not self.placed[i] for i, (qa, _) in enumerate(self.adr))
        return Outcome(success=bool(self.placed.all()), failed=bool(missed), score=float(score))

    def privileged(self, model, data) -> np.ndarray:
        i = int(np.argmin(self.placed)) if not self.placed.all() else self.N - 1
        qa, va = self.adr[i]
        place = self.box_pos + [0, 0, 0.05]
        return np.concatenate(
            [
                data.qpos[qa : qa + 3],
                data.qvel[va : va + 3],
                place,
                [float(self.placed[i])],
                [self.belt_speed],
            ]
        )


class ConveyorPickLow(ConveyorPick):
    name = "ConveyorPickLow"
    belt_speed = 0.04


class ConveyorPickMid(ConveyorPick):
    name = "ConveyorPickMid"
    belt_speed = 0.06


class ConveyorPickHigh(ConveyorPick):
    name = "ConveyorPickHigh"
    belt_speed = 0.08
