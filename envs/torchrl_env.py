"""The native TorchRL env: ``num_scenes`` scenes of one task stepped in one process.

All scenes share one compiled model and one renderer; one TensorDict carries the
whole batch, so TorchRL's per-step cost is paid once per batch, not once per scene.
Keys follow ``torchrl.data.vla``: ``("observation", "image")`` uint8 [*B, 3, H, W],
``("observation", "state")`` float32 [*B, 7], ``language_instruction`` (strings),
plus ``privileged`` float32 [*B, P] (for experts and critics, never a policy input
by default), ``success`` bool [*B, 1] and ``score`` float32 [*B, 1].

A reset TensorDict may carry ``episode_seed`` (int64 [*B]) to choose each episode's
layout exactly (-1: no choice). It is declared in the env's state spec, so it reaches the
env through ``ParallelEnv`` and any ``TransformedEnv``; every reset writes -1 back, so a
carried value pins one episode, never the next. Otherwise scene ``i`` takes its seeds
from ``episode_seeds[i::num_scenes]`` in order, one per reset (so that auto-resetting
collectors play a fixed set of held-out episodes), and then from the env's generator
(``set_seed``).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import threading
import traceback
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import mujoco
import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, ParallelEnv

from envs.base import TaskSim, check_action
from envs.registry import task_class
from envs.robot import ACTION_DIM, STATE_DIM
from envs.scene import build_model, check_image_size, make_renderer

SEED_KEY = "episode_seed"
SKIP_RENDER_KEY = "skip_render"  # true: this step's frame is not needed (inside a macro action)


class MvlaEnv(EnvBase):
    """TorchRL env of one task; batch ``[]`` (one scene) or ``[num_scenes]``."""

    batch_locked = True

    def __init__(
        self,
        task: str,
        num_scenes: int | None = None,
        image_size: int = 64,
        wrist_camera: bool = False,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        episode_seeds: list[int] | None = None,
    ):
        self.task_cls = task_class(task)
        self.image_size = check_image_size(image_size)
        if num_scenes is not None and num_scenes < 1:
            raise ValueError(f"num_scenes must be >= 1 or None, got {num_scenes}")
        batch = torch.Size([] if num_scenes is None else [num_scenes])
        super().__init__(batch_size=batch, device=device)
        model = build_model(self.task_cls.objects_xml())
        self.sims = [TaskSim(self.task_cls, model) for _ in range(num_scenes or 1)]
        # an OpenGL context serves the thread that made it current first: one renderer per
        # calling thread (a Ray actor builds its env in one thread and steps it in another)
        self._renderers = {threading.get_ident(): make_renderer(model, self.image_size)}
        self.wrist_camera = wrist_camera
        self.rng = np.random.default_rng(seed)
        n = len(self.sims)
        self._seed_queues = [list(episode_seeds[i::n]) if episode_seeds else [] for i in range(n)]
        self._make_specs()
        self._instructions = None
        n, size, p = len(self.sims), self.image_size, self.task_cls.layout().size
        self._latest = {
            "image": np.zeros((n, size, size, 3), np.uint8),
            "state": np.zeros((n, STATE_DIM), np.float32),
            "privileged": np.zeros((n, p), np.float32),
            "success": np.zeros((n, 1), bool),
            "score": np.zeros((n, 1), np.float32),
        }
        if wrist_camera:
            self._latest["wrist_image"] = np.zeros((n, size, size, 3), np.uint8)
        self._terminated, self._truncated = np.zeros(n, bool), np.zeros(n, bool)

    def _make_specs(self) -> None:
        b, n = self.batch_size, self.image_size
        image = Bounded(0, 255, (*b, 3, n, n), dtype=torch.uint8, device=self.device)
        obs = {"image": image, "state": Unbounded((*b, STATE_DIM), device=self.device)}
        if self.wrist_camera:
            obs["wrist_image"] = image.clone()
        self.observation_spec = Composite(
            observation=Composite(obs, shape=b),
            language_instruction=NonTensor(shape=b, example_data="touch the cup", device=self.device),
            privileged=Unbounded((*b, self.task_cls.layout().size), device=self.device),
            success=Categorical(2, (*b, 1), dtype=torch.bool, device=self.device),
            score=Unbounded((*b, 1), device=self.device),
            shape=b,
        )
        self.action_spec = Bounded(-1.0, 1.0, (*b, ACTION_DIM), device=self.device)
        self.state_spec = Composite(
            {SEED_KEY: Unbounded(b, dtype=torch.int64, device=self.device)}, shape=b, device=self.device
        )
        self.reward_spec = Unbounded((*b, 1), device=self.device)
        flag = Categorical(2, (*b, 1), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=b)

    @property
    def renderer(self) -> mujoco.Renderer:
        """This thread's renderer (made on its first call)."""
        thread = threading.get_ident()
        if thread not in self._renderers:
            self._renderers[thread] = make_renderer(self.sims[0].model, self.image_size)
        return self._renderers[thread]

    def _render(self, sim: TaskSim, camera: str) -> np.ndarray:
        renderer = self.renderer
        renderer.update_scene(sim.data, camera=camera)
        return renderer.render()

    def _refresh(self, indices: np.ndarray) -> None:
        """Observe the scenes ``indices`` into the per-scene latest observation (render only those)."""
        latest = self._latest
        for i in indices:
            sim = self.sims[i]
            latest["state"][i], latest["privileged"][i] = sim.observe()
            latest["image"][i] = self._render(sim, "front")
            if self.wrist_camera:
                latest["wrist_image"][i] = self._render(sim, "wrist")
            latest["success"][i] = sim.outcome.success
            latest["score"][i] = sim.outcome.score

    def _pack(self, extra: dict[str, np.ndarray]) -> TensorDict:
        """The output TensorDict of every scene (from the latest observations), squeezed if unbatched."""
        c = {k: torch.from_numpy(v.copy()) for k, v in self._latest.items()}
        obs = {"image": c["image"].permute(0, 3, 1, 2), "state": c["state"]}
        if self.wrist_camera:
            obs["wrist_image"] = c["wrist_image"].permute(0, 3, 1, 2)
        out = {
            "observation": obs,
            "privileged": c["privileged"],
            "success": c["success"],
            "score": c["score"],
        }
        out.update({k: torch.from_numpy(v).unsqueeze(-1) for k, v in extra.items()})
        td = TensorDict(out, batch_size=[len(self.sims)], device=self.device)
        if not self.batch_size:
            td = td[0]
        if self._instructions is None:  # instructions change only on reset
            texts = [s.instruction for s in self.sims]
            batched = bool(self.batch_size)
            self._instructions = NonTensorStack.from_list(texts) if batched else NonTensorData(texts[0])
        td.set("language_instruction", self._instructions)
        return td

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        n = len(self.sims)
        mask = np.ones(n, bool)
        seeds = None
        if tensordict is not None:
            reset = tensordict.get("_reset", None)
            if reset is not None:
                mask = reset.reshape(n).cpu().numpy()
            seeds = tensordict.get(SEED_KEY, None)
            if seeds is not None:
                seeds = seeds.reshape(n).cpu().numpy()
        indices = np.flatnonzero(mask)
        self._instructions = None
        for i in indices:
            if seeds is not None and seeds[i] >= 0:
                seed = int(seeds[i])
            elif self._seed_queues[i]:
                seed = int(self._seed_queues[i].pop(0))
            else:
                seed = int(self.rng.integers(2**31 - 1))
            self.sims[i].reset(seed)
        # scenes that were not reset keep their cached observation: TorchRL only reads
        # the entries of the scenes it asked to reset
        self._refresh(indices)
        self._terminated[indices] = self._truncated[indices] = False
        flag = np.zeros(n, bool)
        out = self._pack({"done": flag, "terminated": flag, "truncated": flag})
        out.set(SEED_KEY, torch.full(self.batch_size, -1, dtype=torch.int64, device=self.device))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        """Step every scene, or only those a ``"_step"`` mask [*B] names (TorchRL's partial
        steps, as ``MultiAction`` sends once some scenes are done inside a macro action):
        the others keep their observation and done flags and get no reward."""
        n = len(self.sims)
        actions = check_action(tensordict.get("action").cpu().numpy(), tuple(self.batch_size))
        actions = actions.reshape(n, ACTION_DIM)
        partial = tensordict.get("_step", None)
        active = np.ones(n, bool) if partial is None else partial.reshape(n).cpu().numpy()
        indices = np.flatnonzero(active)
        reward = np.zeros(n, np.float32)
        for i in indices:
            reward[i], self._terminated[i], self._truncated[i] = self.sims[i].step(actions[i])
        self._refresh(indices)
        return self._pack(
            {
                "reward": reward,
                "terminated": self._terminated.copy(),
                "truncated": self._truncated.copy(),
                "done": self._terminated | self._truncated,
            }
        )

    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        # this thread's renderer only: another thread's context cannot be released here
        renderer = getattr(self, "_renderers", {}).pop(threading.get_ident(), None)
        if renderer is not None:
            renderer.close()
        super().close(raise_if_closed=raise_if_closed)


class _ReportingFactory:
    """Builds a worker's env whose ``_step`` / ``_reset`` write their exception's traceback
    to ``<error_dir>/<pid>.txt`` before raising: the parent reads it to say why."""

    def __init__(self, create: Callable[[], EnvBase], error_dir: str):
        self.create, self.error_dir = create, error_dir

    def __call__(self) -> EnvBase:
        env = self.create()
        for name in ("_step", "_reset"):
            setattr(env, name, self._reporting(getattr(env, name)))
        return env

    def _reporting(self, fn):
        def call(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except Exception:
                path = Path(self.error_dir) / f"{os.getpid()}.txt"
                path.write_text(traceback.format_exc())
                raise

        return call


class CheckedParallelEnv(ParallelEnv):
    """``ParallelEnv`` of ``MvlaEnv`` workers that checks actions in this process before
    sending them (a bad action is a ``ValueError`` here that says what is wrong, not a dead
    worker), raises a worker's own exception message when a worker fails anyway (TorchRL
    says only "worker N dead"), and, as its workers do, reports ``episode_seed`` -1 after a
    reset."""

    def __init__(self, num_workers: int, create_env_fn: Callable[[], EnvBase], **kwargs):
        self._error_dir = tempfile.mkdtemp(prefix="mvla-workers-")
        super().__init__(num_workers, _ReportingFactory(create_env_fn, self._error_dir), **kwargs)

    @contextmanager
    def _worker_errors(self):
        try:
            yield
        except RuntimeError as e:
            reports = sorted(Path(self._error_dir).glob("*.txt"))
            if not reports:
                raise
            self._failed = True
            last = reports[0].read_text().strip().splitlines()
            raise RuntimeError(
                f"a worker env failed: {last[-1]}\n\nworker traceback:\n" + "\n".join(last)
            ) from e

    def _checked(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action", None)
        if action is not None:
            check_action(action.detach().cpu().numpy(), tuple(self.batch_size))
        return tensordict

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        with self._worker_errors():
            out = super()._reset(tensordict, **kwargs)
        out.set(SEED_KEY, torch.full(self.batch_size, -1, dtype=torch.int64, device=self.device))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        with self._worker_errors():
            return super()._step(self._checked(tensordict))

    def step_and_maybe_reset(self, tensordict: TensorDictBase):
        with self._worker_errors():
            return super().step_and_maybe_reset(self._checked(tensordict))

    def close(self, *, raise_if_closed: bool = True) -> None:
        try:
            super().close(raise_if_closed=raise_if_closed)
        except RuntimeError:
            if not getattr(self, "_failed", False):  # already reported with its reason
                raise
        finally:
            shutil.rmtree(self._error_dir, ignore_errors=True)
