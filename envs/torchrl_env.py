"""The native TorchRL env: ``num_scenes`` scenes of one task stepped in one process.

All scenes share one compiled model and one renderer; one TensorDict carries the
whole batch, so TorchRL's per-step cost is paid once per batch, not once per scene.
Keys follow ``torchrl.data.vla``: ``("observation", "image")`` uint8 [*B, 3, H, W],
``("observation", "state")`` float32 [*B, 7], ``language_instruction`` (strings),
plus ``privileged`` float32 [*B, P] (for experts and critics, never a policy input
by default), ``success`` bool [*B, 1] and ``score`` float32 [*B, 1].

A reset TensorDict may carry ``episode_seed`` (int64 [*B]) to choose each episode's
layout exactly; otherwise seeds are drawn from the env's generator (``set_seed``).
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from envs.base import TaskSim, check_action
from envs.registry import task_class
from envs.robot import ACTION_DIM, STATE_DIM
from envs.scene import build_model, check_image_size

SEED_KEY = "episode_seed"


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
    ):
        self.task_cls = task_class(task)
        self.image_size = check_image_size(image_size)
        if num_scenes is not None and num_scenes < 1:
            raise ValueError(f"num_scenes must be >= 1 or None, got {num_scenes}")
        batch = torch.Size([] if num_scenes is None else [num_scenes])
        super().__init__(batch_size=batch, device=device)
        model = build_model(self.task_cls.objects_xml())
        self.sims = [TaskSim(self.task_cls, model) for _ in range(num_scenes or 1)]
        self.renderer = mujoco.Renderer(model, self.image_size, self.image_size)
        self.wrist_camera = wrist_camera
        self.rng = np.random.default_rng(seed)
        self._make_specs()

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
        self.reward_spec = Unbounded((*b, 1), device=self.device)
        flag = Categorical(2, (*b, 1), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=b)

    def _render(self, sim: TaskSim, camera: str) -> np.ndarray:
        self.renderer.update_scene(sim.data, camera=camera)
        return self.renderer.render()

    def _images(self, camera: str) -> torch.Tensor:
        frames = np.stack([self._render(sim, camera) for sim in self.sims])
        return torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()

    def _observation(self) -> dict:
        obs = {
            "image": self._images("front"),
            "state": torch.from_numpy(np.stack([s.state() for s in self.sims])),
        }
        if self.wrist_camera:
            obs["wrist_image"] = self._images("wrist")
        out = {
            "observation": obs,
            "privileged": torch.from_numpy(np.stack([s.privileged() for s in self.sims])),
            "success": torch.tensor([[s.outcome.success] for s in self.sims]),
            "score": torch.tensor([[s.outcome.score] for s in self.sims], dtype=torch.float32),
        }
        return out

    def _pack(self, out: dict) -> TensorDict:
        """Build the output TensorDict from [n_scenes, ...] tensors, squeezing if unbatched."""
        instructions = [s.instruction for s in self.sims]
        td = TensorDict(out, batch_size=[len(self.sims)], device=self.device)
        if not self.batch_size:
            td = td[0]
            td.set("language_instruction", NonTensorData(instructions[0]))
        else:
            td.set("language_instruction", NonTensorStack.from_list(instructions))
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
        for i in np.flatnonzero(mask):
            seed = int(seeds[i]) if seeds is not None else int(self.rng.integers(2**31 - 1))
            self.sims[i].reset(seed)
        out = self._observation()
        flag = torch.zeros(n, 1, dtype=torch.bool)
        out.update(done=flag, terminated=flag.clone(), truncated=flag.clone())
        return self._pack(out)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        actions = tensordict.get("action").reshape(len(self.sims), ACTION_DIM).cpu().numpy()
        results = [sim.step(check_action(a)) for sim, a in zip(self.sims, actions, strict=True)]
        reward, terminated, truncated = (np.array(col) for col in zip(*results, strict=True))
        out = self._observation()
        out["reward"] = torch.from_numpy(reward.astype(np.float32)).unsqueeze(-1)
        out["terminated"] = torch.from_numpy(terminated).unsqueeze(-1)
        out["truncated"] = torch.from_numpy(truncated).unsqueeze(-1)
        out["done"] = out["terminated"] | out["truncated"]
        return self._pack(out)

    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "renderer", None) is not None:
            self.renderer.close()
            self.renderer = None
        super().close(raise_if_closed=raise_if_closed)
