"""From action chunks to one action per step, with the history as TorchRL recurrent state.

``ensemble`` (CogACT's adaptive action ensemble): keep the last K chunks; for the
current step take each chunk's entry for this step, weight by exp(alpha * cos(pred_i,
newest)), normalise, average; the gripper is binarised. ``open_loop``: run the first k
actions of a chunk, then ask for a new one. State lives under ``"execution"``: read at
the root, written to ``("next", "execution")``, cleared on ``is_init``. ``chunk``: the
first k actions are one macro action ``action`` [*B, k, A] that the env executes in one
step through TorchRL's ``MultiAction`` transform (rewards summed): a policy call per k
env steps and no execution state, the MDP of DPPO's action chunking (``MacroAction``
also tells the env which of those steps' frames nobody will see).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs import MultiAction, TensorDictPrimer

from envs.torchrl_env import SKIP_RENDER_KEY
from mvla_rl.config import ExecutionConfig

MODES = ("ensemble", "open_loop", "chunk")


class ChunkExecutor:
    def __init__(self, cfg: ExecutionConfig, chunk: int, action_dim: int):
        if cfg.mode not in MODES:
            raise ValueError(f"unknown execution mode {cfg.mode!r}: use one of {MODES}")
        if cfg.mode != "ensemble" and not 1 <= cfg.open_loop_steps <= chunk:
            raise ValueError(f"open_loop_steps must be in 1..{chunk}, got {cfg.open_loop_steps}")
        self.cfg, self.chunk, self.action_dim = cfg, chunk, action_dim

    def _spec(self) -> dict[str, Unbounded]:
        a, t = self.action_dim, self.chunk
        if self.cfg.mode == "ensemble":
            k = self.cfg.ensemble_chunks
            return {
                "chunks": Unbounded((k, t, a)),
                "age": Unbounded((k,), dtype=torch.int64),
                "valid": Unbounded((k,), dtype=torch.bool),
            }
        if self.cfg.mode == "open_loop":
            return {
                "queue": Unbounded((self.cfg.open_loop_steps, a)),
                "left": Unbounded((1,), dtype=torch.int64),
            }
        return {}  # chunk: the env executes the whole macro action, nothing to carry

    def primer(self) -> Composite:
        spec = self._spec()
        return Composite(execution=Composite(spec)) if spec else Composite()

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The ``TensorDictPrimer`` that declares the chunk history in an env's specs."""
        return TensorDictPrimer(self.primer(), expand_specs=True)

    @property
    def state_keys(self) -> list[tuple[str, str]]:
        return [("execution", k) for k in self._spec()]

    def empty(self, batch: tuple[int, ...], device: torch.device | str = "cpu") -> TensorDict:
        spec = self._spec()
        if not spec:
            return TensorDict({}, batch_size=batch, device=device)
        return Composite(spec).zero().expand(*batch).clone().to(device)

    def needs_chunk(self, state: TensorDictBase, is_init: Tensor) -> Tensor:
        """[B] bool: which environments need a new chunk this step."""
        if self.cfg.mode != "open_loop":
            return torch.ones(state.batch_size, dtype=torch.bool, device=is_init.device)
        return (state["left"].squeeze(-1) <= 0) | is_init

    def step(
        self, state: TensorDictBase, chunk: Tensor, is_init: Tensor, need: Tensor
    ) -> tuple[Tensor, TensorDict]:
        """Flat batch: state [B], chunk [B, T, A] (unnormalised), is_init/need [B] -> action [B, A]
        ([B, k, A] in ``chunk`` mode; the gripper, the last dim, binarised to -1 / +1 in every
        mode when ``binarize_gripper``)."""
        if self.cfg.mode == "chunk":
            return self._gripper(chunk[:, : self.cfg.open_loop_steps]), state
        if self.cfg.mode == "open_loop":
            k = self.cfg.open_loop_steps
            queue = torch.where(need[:, None, None], chunk[:, :k], state["queue"])
            left = torch.where(need[:, None], torch.full_like(state["left"], k), state["left"])
            action = self._gripper(queue[torch.arange(queue.shape[0]), (k - left).squeeze(-1)])
            return action, TensorDict({"queue": queue, "left": left - 1}, batch_size=state.batch_size)
        keep = ~is_init[:, None]
        chunks = torch.cat([chunk[:, None], state["chunks"][:, :-1]], 1)
        age = torch.cat([torch.zeros_like(state["age"][:, :1]), state["age"][:, :-1] + 1], 1)
        valid = torch.cat([torch.ones_like(keep), state["valid"][:, :-1] & keep], 1) & (age < self.chunk)
        idx = age.clamp(max=self.chunk - 1)[..., None, None].expand(-1, -1, 1, self.action_dim)
        preds = torch.gather(chunks, 2, idx).squeeze(2)  # [B, K, A]: each chunk's entry for now
        weights = torch.exp(self.cfg.ensemble_alpha * F.cosine_similarity(preds, preds[:, :1], dim=-1))
        weights = weights * valid
        action = self._gripper((weights[..., None] * preds).sum(1) / weights.sum(1, keepdim=True))
        return action, TensorDict({"chunks": chunks, "age": age, "valid": valid}, batch_size=state.batch_size)

    def _gripper(self, action: Tensor) -> Tensor:
        if not self.cfg.binarize_gripper:
            return action
        return torch.cat([action[..., :-1], torch.where(action[..., -1:] > 0, 1.0, -1.0)], -1)


class MacroAction(MultiAction):
    """TorchRL's ``MultiAction`` (rewards summed) that also sets ``SKIP_RENDER_KEY`` on
    every step of a macro action but the last: the policy sees only the last step's
    observation, so an env that declares the key (the dm-control ones) need not render
    the others; envs that do not declare it never receive it."""

    def __init__(self):
        super().__init__(reward_aggregation="sum")

    def _write_chunk_action(self, td, index, global_idx, active, *, actions):
        td = super()._write_chunk_action(td, index, global_idx, active, actions=actions)
        skip = torch.full((*td.shape, 1), index < len(actions) - 1, device=td.device)
        return td.set(SKIP_RENDER_KEY, skip)
