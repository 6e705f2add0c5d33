"""InterceptSlow / Medium / Fast: stop a rolling ball inside the target zone.

The ball rolls from the far side towards the robot's edge at a random speed and
heading; a green zone spans the table in front of the robot. The gripper must be in
the ball's path when it reaches the zone, so that it is deflected (turned back or
stopped) inside the zone; a ball that crosses the zone's near edge is lost. One frame
shows where the ball is, not where it goes: its velocity is observable only across
frames. Score: 100 on success.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from envs.base import Outcome, Task, free_qpos, mocap_id
from envs.scene import rgba

BALL_R = 0.022
ZONE_HALF = 0.05  # half depth of the target zone (y)


class Intercept(Task):
    kind = "imagination"
    max_steps = 40
    speed: ClassVar[tuple[float, float]]
    home = (0.0, -0.08, 0.1, 0.0, 0.0, 0.0)
    home_gap = 0.0
    fields: ClassVar[dict[str, int]] = {"ball_pos": 3, "ball_vel": 3, "zone_y": 1}
    INSTRUCTIONS = (
        "stop the rolling ball in the green zone",
        "intercept the ball before it leaves the green zone",
        "block the ball inside the green area",
        "catch the rolling ball in the target zone",
    )

    @classmethod
    def objects_xml(cls) -> str:
        return (
            f'<body name="ball" pos="0 0.3 {BALL_R}"><freejoint/>'
            f'<geom type="sphere" size="{BALL_R}" mass="0.05" rgba="{rgba("orange")}" '
            f'friction="1 0.005 0.0001" solref="0.01 1"/></body>'
            f'<body name="zone" mocap="true" pos="0 0 -1"><geom type="box" size="0.32 {ZONE_HALF} 0.0005" '
            f'rgba="0.2 0.7 0.3 1" contype="0" conaffinity="0"/></body>'
        )

    def bind(self, model) -> None:
        self.qadr, self.vadr = free_qpos(model, "ball")
        self.zone = mocap_id(model, "zone")

    def reset(self, model, data, rng) -> str:
        self.zone_y = -0.08 + rng.uniform(-0.02, 0.02)
        data.mocap_pos[self.zone] = [0.0, self.zone_y, 0.0005]
        start = np.array([rng.uniform(-0.15, 0.15), 0.27 + rng.uniform(-0.02, 0.02)])
        goal = np.array([rng.uniform(-0.15, 0.15), self.zone_y])
        heading = (goal - start) / np.linalg.norm(goal - start)
        v = heading * rng.uniform(*self.speed)
        data.qpos[self.qadr : self.qadr + 7] = [start[0], start[1], BALL_R, 1, 0, 0, 0]
        # rolling without slip: v = w x (r z)
        data.qvel[self.vadr : self.vadr + 6] = [v[0], v[1], 0, -v[1] / BALL_R, v[0] / BALL_R, 0]
        return str(rng.choice(self.INSTRUCTIONS))

    def set_hidden(self, model, data, value) -> None:
        """Give the ball the planar velocity ``value`` (m/s), rolling without slip."""
        vx, vy = value
        data.qvel[self.vadr : self.vadr + 6] = [vx, vy, 0, -vy / BALL_R, vx / BALL_R, 0]

    def evaluate(self, model, data, t, tool) -> Outcome:
        x, y = data.qpos[self.qadr : self.qadr + 2]
        vy = data.qvel[self.vadr + 1]
        in_zone = abs(y - self.zone_y) < ZONE_HALF
        if in_zone and vy > -0.02:
            return Outcome(success=True, score=100.0)
        lost = y < self.zone_y - ZONE_HALF or abs(x) > 0.45 or y > 0.55
        return Outcome(failed=bool(lost))

    def privileged(self, model, data) -> np.ndarray:
        pos = data.qpos[self.qadr : self.qadr + 3]
        vel = data.qvel[self.vadr : self.vadr + 3]
        return np.concatenate([pos, vel, [self.zone_y]])


class InterceptSlow(Intercept):
    name = "InterceptSlow"
    speed = (0.25, 0.4)


class InterceptMedium(Intercept):
    name = "InterceptMedium"
    speed = (0.4, 0.6)


class InterceptFast(Intercept):
    name = "InterceptFast"
    speed = (0.6, 0.8)
