"""The task base: one scene's simulation, and the gymnasium env around it.

``Task`` subclasses say what is on the table and how an episode unfolds;
``TaskSim`` owns one ``MjData`` and steps it; ``TaskEnv`` is the gymnasium env.
The TorchRL env (``envs.torchrl_env``) batches several ``TaskSim`` over one model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from envs.robot import ACTION_DIM, STATE_DIM, GripperController
from envs.scene import HIDDEN, SUBSTEPS, build_model, check_image_size, make_renderer

HEADER = {"tool": 3, "cmd": 3, "rpy": 3, "gap": 1, "step": 1}


class Layout:
    """Named slices of a flat privileged vector: ``layout.get(x, "tool")``."""

    def __init__(self, fields: dict[str, int]):
        self.fields = {**HEADER, **fields}
        self.slices: dict[str, slice] = {}
        start = 0
        for name, size in self.fields.items():
            self.slices[name] = slice(start, start + size)
            start += size
        self.size = start

    def get(self, x: Any, name: str) -> Any:
        return x[..., self.slices[name]]


@dataclass
class Outcome:
    success: bool = False
    failed: bool = False
    score: float = 0.0


class Task:
    """One task family member. Subclasses set the class attributes and hooks.

    Hooks run on one scene: ``reset`` draws a layout and returns the instruction,
    ``pre_step`` moves scripted things (cues, belts) before physics, ``evaluate``
    scores the new state, ``privileged`` reports the task fields of the layout.
    """

    name: ClassVar[str]
    max_steps: ClassVar[int]
    kind: ClassVar[str]  # "memory" | "imagination" | "general"
    chance: ClassVar[float | None] = None
    # bumped when what an episode shows or scores changes: demos of another version are refused
    version: ClassVar[int] = 0
    fields: ClassVar[dict[str, int]] = {}
    home: ClassVar[tuple[float, ...]] = (0.0, -0.2, 0.2, 0.0, 0.0, 0.0)  # x y z yaw pitch roll
    home_gap: ClassVar[float] = 0.08

    @classmethod
    def layout(cls) -> Layout:
        return Layout(cls.fields)

    @classmethod
    def gym_id(cls) -> str:
        """The gymnasium id, ``mvla/<name>-v<version>``."""
        return f"mvla/{cls.name}-v{cls.version}"

    @classmethod
    def instructions(cls) -> tuple[str, ...]:
        """Every instruction ``reset`` can return (a tokeniser's corpus)."""
        return tuple(cls.INSTRUCTIONS)  # type: ignore[attr-defined]

    @classmethod
    def objects_xml(cls) -> str:
        raise NotImplementedError

    def bind(self, model: mujoco.MjModel) -> None:
        """Look up body and joint ids once."""

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> str:
        raise NotImplementedError

    def pre_step(self, model: mujoco.MjModel, data: mujoco.MjData, t: int) -> None:
        """Scripted motion for step ``t`` (the step about to be simulated)."""

    def evaluate(self, model: mujoco.MjModel, data: mujoco.MjData, t: int, tool: np.ndarray) -> Outcome:
        raise NotImplementedError

    def privileged(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        raise NotImplementedError

    def set_hidden(self, model: mujoco.MjModel, data: mujoco.MjData, value) -> None:
        """Change what the task hides (the ball's cup, the cue colour, the order, the
        ball's velocity) and nothing else: counterfactual episodes for tests and analysis."""
        raise NotImplementedError(f"{self.name} hides nothing")


def mocap_id(model: mujoco.MjModel, body: str) -> int:
    return int(model.body_mocapid[model.body(body).id])


def hide(data: mujoco.MjData, mocap: int) -> None:
    data.mocap_pos[mocap] = HIDDEN


def free_qpos(model: mujoco.MjModel, body: str) -> tuple[int, int]:
    """qpos and qvel addresses of a body's free joint."""
    joint = model.body(body).jntadr[0]
    return int(model.jnt_qposadr[joint]), int(model.jnt_dofadr[joint])


class TaskSim:
    """One scene: a task, its ``MjData`` and the gripper controller.

    ``model`` may be shared with other scenes of the same task (it is never written).
    """

    def __init__(self, task_cls: type[Task], model: mujoco.MjModel | None = None):
        self.task_cls = task_cls
        self.model = model if model is not None else build_model(task_cls.objects_xml())
        self.data = mujoco.MjData(self.model)
        self.task = task_cls()
        self.task.bind(self.model)
        self.controller = GripperController(self.model)
        self.layout = task_cls.layout()
        self.tool_site = self.model.site("tool").id
        self.t = 0
        self.instruction = ""
        self.outcome = Outcome()

    def reset(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.controller.reset(self.data, np.array(self.task_cls.home), self.task_cls.home_gap)
        self.instruction = self.task.reset(self.model, self.data, rng)
        mujoco.mj_forward(self.model, self.data)
        self.t = 0
        self.outcome = Outcome()

    def step(self, action: np.ndarray) -> tuple[float, bool, bool]:
        """Advance one control step; returns (reward, terminated, truncated).

        Once an episode has ended (success or failure) its outcome is final: stepping
        on moves the physics but scores nothing more.
        """
        self.controller.apply(self.data, action)
        self.task.pre_step(self.model, self.data, self.t)
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        self.t += 1
        ended = self.outcome.success or self.outcome.failed
        if not ended:
            self.outcome = self.task.evaluate(self.model, self.data, self.t, self.tool())
        reward = float(self.outcome.success and not ended)
        terminated = self.outcome.success or self.outcome.failed
        truncated = not terminated and self.t >= self.task_cls.max_steps
        return reward, terminated, truncated

    def tool(self) -> np.ndarray:
        return self.data.site_xpos[self.tool_site].copy()

    def state(self) -> np.ndarray:
        return self.controller.state(self.data)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        """(proprioception [10], privileged [P]) of the current state."""
        s = self.state()
        rpy_gap = s[3:7]  # roll, pitch, yaw, finger gap
        head = np.concatenate([self.tool(), self.controller.target[:3], rpy_gap, [self.t]])
        return s, np.concatenate([head, self.task.privileged(self.model, self.data)]).astype(np.float32)

    def privileged(self) -> np.ndarray:
        return self.observe()[1]


def check_action(action: Any, batch_shape: tuple[int, ...] = ()) -> np.ndarray:
    """Finite 7-D action(s) in [-1, 1] of shape ``[*batch_shape, 7]``, or a ValueError
    that says what is wrong."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (*batch_shape, ACTION_DIM):
        raise ValueError(f"action must have shape {(*batch_shape, ACTION_DIM)}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action has non-finite values: {a.tolist()}")
    if np.any(np.abs(a) > 1.0 + 1e-6):
        raise ValueError(f"action is outside the action space [-1, 1]: {a.tolist()}")
    return a


class TaskEnv(gym.Env):
    """Gymnasium env of one task: ``mvla/<Task>-v<version>``.

    Observation (a Dict): ``image`` uint8 [H, W, 3] from the front camera,
    ``state`` float32 [10] (``[x, y, z, roll, pitch, yaw, gap, cmd_x, cmd_y, cmd_z]``: the
    hand's pose, finger gap and commanded position), ``instruction`` (text), and
    ``wrist_image`` when ``wrist_camera=True``. The reward is 1 on the step that succeeds;
    ``info`` carries ``success``, ``score`` and ``privileged`` float32 [P] (the simulator
    state, which holds the hidden answer: for experts, critics and probes, never in the
    observation, so a learner given the observation cannot read it).

    ``instruction_format="bytes"`` gives the instruction as UTF-8 bytes zero-padded in
    a uint8 [256] Box (stable-baselines3 accepts only array observations);
    ``decode_instruction`` turns it back into text.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: type[Task],
        image_size: int = 64,
        wrist_camera: bool = False,
        render_mode: str | None = "rgb_array",
        instruction_format: str = "text",
    ):
        if instruction_format not in ("text", "bytes"):
            raise ValueError(f"instruction_format must be 'text' or 'bytes', got {instruction_format!r}")
        self.instruction_format = instruction_format
        self.image_size = check_image_size(image_size)
        self.sim = TaskSim(task)
        self.wrist_camera = wrist_camera
        self.render_mode = render_mode
        self._renderer: mujoco.Renderer | None = None
        n = self.image_size
        spaces = {
            "image": gym.spaces.Box(0, 255, (n, n, 3), np.uint8),
            "state": gym.spaces.Box(-STATE_BOUND, STATE_BOUND, (STATE_DIM,), np.float32),
            "instruction": (
                gym.spaces.Text(max_length=MAX_INSTRUCTION, charset=_CHARSET)
                if instruction_format == "text"
                else gym.spaces.Box(0, 255, (MAX_INSTRUCTION,), np.uint8)
            ),
        }
        if wrist_camera:
            spaces["wrist_image"] = gym.spaces.Box(0, 255, (n, n, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = make_renderer(self.sim.model, self.image_size)
        return self._renderer

    def _camera(self, name: str) -> np.ndarray:
        self.renderer.update_scene(self.sim.data, camera=name)
        return self.renderer.render()

    def _obs(self) -> dict[str, Any]:
        obs = {
            "image": self._camera("front"),
            "state": self.sim.state(),
            "instruction": (
                self.sim.instruction
                if self.instruction_format == "text"
                else encode_instruction(self.sim.instruction)
            ),
        }
        if self.wrist_camera:
            obs["wrist_image"] = self._camera("wrist")
        return obs

    def _info(self) -> dict[str, Any]:
        return {
            "success": self.sim.outcome.success,
            "score": self.sim.outcome.score,
            "privileged": self.sim.privileged(),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``options={"episode_seed": s}`` plays the layout ``s`` (as the TorchRL env's
        ``episode_seed``); otherwise the layout seed is drawn from ``seed`` / the env's RNG."""
        super().reset(seed=seed)
        layout = int(self.np_random.integers(2**31 - 1))
        if options and options.get("episode_seed") is not None:
            layout = int(options["episode_seed"])
        self.sim.reset(layout)
        return self._obs(), self._info()

    def step(self, action):
        reward, terminated, truncated = self.sim.step(check_action(action))
        return self._obs(), reward, terminated, truncated, self._info()

    def render(self):
        return self._camera("front")

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


_CHARSET = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789 ,.'-?!:"
MAX_INSTRUCTION = 256
STATE_BOUND = np.float32(np.pi)  # positions are within +-0.45 m, angles within +-pi


def encode_instruction(text: str) -> np.ndarray:
    raw = text.encode("utf-8")
    if len(raw) > MAX_INSTRUCTION:
        raise ValueError(f"instruction longer than {MAX_INSTRUCTION} bytes: {text!r}")
    out = np.zeros(MAX_INSTRUCTION, np.uint8)
    out[: len(raw)] = np.frombuffer(raw, np.uint8)
    return out


def decode_instruction(data: np.ndarray) -> str:
    return bytes(np.asarray(data, np.uint8)).rstrip(b"\0").decode("utf-8")
