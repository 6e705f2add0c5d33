"""The PCMB as TorchRL recurrent state (paper Sec. III-C).

Like ``LSTMModule``: the bank is read at the root (``"memory"``) and written to
``("next", "memory")``; ``primer()`` declares it for ``TensorDictPrimer``; ``is_init``
clears it per environment. Step mode processes one step of a batch ``[*B]``; under
``torchrl.modules.set_recurrent_mode(True)`` a ``[B, T]`` TensorDict is processed in
time order (entries detached when written: no backpropagation through time, unless
``backprop_writes``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules.tensordict_module.rnn import recurrent_mode

from mvla_rl.compiled import Backend
from mvla_rl.config import MemoryConfig
from mvla_rl.keys import FEATURES, MEMORY_KEY
from mvla_rl.memory import bank
from mvla_rl.memory.retrieval import MemoryStream

P, C = (FEATURES, "perceptual"), (FEATURES, "cognitive")
P_MEM, C_MEM = (FEATURES, "perceptual_mem"), (FEATURES, "cognitive_mem")
STREAMS = {"perceptual": ("perceptual",), "cognitive": ("cognitive",), "both": ("perceptual", "cognitive")}


class PerceptualCognitiveMemory(TensorDictModuleBase):
    """Retrieval + fusion + write-back/consolidation for the enabled streams."""

    def __init__(
        self,
        cfg: MemoryConfig,
        n_tokens: int,
        perceptual_width: int,
        cognitive_width: int,
        compiled: Backend = "eager",
    ):
        """``compiled``: how inference runs a full bank's retrieval (``mvla_rl.compiled``)."""
        super().__init__()
        if cfg.streams not in STREAMS:
            raise ValueError(f"unknown memory streams {cfg.streams!r}: use {list(STREAMS)}")
        self.cfg = cfg
        self.streams = STREAMS[cfg.streams]
        self.shapes = {"perceptual": (n_tokens, perceptual_width), "cognitive": (1, cognitive_width)}
        self.stream = nn.ModuleDict(
            {
                s: MemoryStream(
                    self.shapes[s][1],
                    cfg.layers,
                    cfg.heads,
                    cfg.fusion,
                    cfg.timestep_encoding,
                    cfg.shared_qk,
                    cfg.key_init,
                    cfg.qk_norm,
                    cfg.gate_bias,
                    compiled,
                    n_tokens if cfg.token_position and s == "perceptual" else 0,
                )
                for s in self.streams
            }
        )
        self.state_keys = [(MEMORY_KEY, "step")] + [
            (MEMORY_KEY, f"{s}{suffix}") for s in self.streams for suffix in ("", "_time", "_valid")
        ]
        self.in_keys = [P, C, "is_init", *self.state_keys]
        self.out_keys = [P_MEM, C_MEM, *[("next", *k) for k in self.state_keys]]
        self._spec = self._make_primer()

    def primer(self) -> Composite:
        """The state's spec per environment, for ``TensorDictPrimer`` (zeros = empty bank)."""
        return self._spec.clone()

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The ``TensorDictPrimer`` that declares the bank in an env's specs (TorchRL's
        ``get_primers_from_module`` finds it)."""
        return TensorDictPrimer(self.primer(), expand_specs=True)

    def _make_primer(self) -> Composite:
        cap = self.cfg.length
        spec = {"step": Unbounded((1,), dtype=torch.int64)}
        for s in self.streams:
            n, d = self.shapes[s]
            spec[s] = Unbounded((cap, n, d) if s == "perceptual" else (cap, d))
            spec[f"{s}_time"] = Unbounded((cap,))
            spec[f"{s}_valid"] = Unbounded((cap,), dtype=torch.bool)
        return Composite(memory=Composite(spec))

    def empty(self, batch: tuple[int, ...], device: torch.device | str = "cpu") -> TensorDict:
        return self.primer()[MEMORY_KEY].zero().expand(*batch).clone().to(device)

    def _check(self, memory: TensorDictBase) -> None:
        expected = self._spec[MEMORY_KEY]
        batch = memory.batch_size
        for key, spec in expected.items():
            value = memory.get(key, None)
            if value is None:
                raise KeyError(f"memory state has no {key!r} (expected keys {sorted(expected.keys())})")
            if tuple(value.shape) != (*batch, *spec.shape):
                raise ValueError(
                    f"memory state {key!r} has shape {tuple(value.shape)}, this policy's memory "
                    f"expects {(*batch, *spec.shape)} (length={self.cfg.length}, streams={self.cfg.streams})"
                )
            # one reduction first (a NaN or inf anywhere makes the sum non-finite), exact if it is not
            floating = value.is_floating_point()
            if floating and not torch.isfinite(value.sum()) and not torch.isfinite(value).all():
                raise ValueError(f"memory state {key!r} has non-finite values")

    def step(
        self,
        p: Tensor,
        c: Tensor,
        memory: TensorDictBase,
        is_init: Tensor,
        episode_step: Tensor | None = None,
        need_weights: bool = False,
    ) -> tuple[Tensor, Tensor, TensorDict, TensorDict | None]:
        """One step for a flat batch: p [B, N, d_p], c [B, d_c], memory [B], is_init [B].

        The new entry's timestep is the bank's own step counter (one per call, as in a
        rollout), or ``episode_step [B]`` when given (dataset frames sampled sparsely
        from an episode). Returns p~, c~, the new state and, with ``need_weights``, the
        retrieval attention per entry (``{stream: [B, L]}``, before the write), else None.
        """
        step = torch.where(is_init.view(-1, 1), 0, memory["step"])
        if episode_step is not None:
            step = episode_step.reshape(-1, 1).to(step.dtype)
        out = {"perceptual": p, "cognitive": c[:, None]}
        new_state = {"step": step + 1}
        weights = {}
        for s in self.streams:
            entries = memory[s] if s == "perceptual" else memory[s][:, :, None]
            entries, times, valid = bank.clear(
                entries, memory[f"{s}_time"], memory[f"{s}_valid"], is_init.view(-1)
            )
            fused, weights[s] = self.stream[s](out[s], entries, times, valid, need_weights)
            if need_weights:
                weights[f"{s}_time"], weights[f"{s}_valid"] = times, valid
            written = fused if self.cfg.write == "fused" else out[s]
            entries, times, valid = bank.write(
                entries,
                times,
                valid,
                written,
                step.view(-1),
                self.cfg.consolidation,
                self.cfg.merged_timestep,
                detach=not self.cfg.backprop_writes,
            )
            out[s] = fused
            new_state[s] = entries if s == "perceptual" else entries[:, :, 0]
            new_state[f"{s}_time"], new_state[f"{s}_valid"] = times, valid
        attention = TensorDict(weights, batch_size=[p.shape[0]]) if need_weights else None
        return (
            out["perceptual"],
            out["cognitive"][:, 0],
            TensorDict(new_state, batch_size=[p.shape[0]]),
            attention,
        )

    def sequence(
        self,
        p: Tensor,
        c: Tensor,
        is_init: Tensor,
        memory: TensorDictBase,
        episode_step: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, TensorDict]:
        """[B, T] in time order from the state ``memory [B]``; returns the final state.
        ``episode_step [B, T]``: the frames' episode steps (see ``step``)."""
        ps, cs = [], []
        for t in range(p.shape[1]):
            ts = None if episode_step is None else episode_step[:, t]
            pt, ct, memory, _ = self.step(p[:, t], c[:, t], memory, is_init[:, t], ts)
            ps.append(pt)
            cs.append(ct)
        return torch.stack(ps, 1), torch.stack(cs, 1), memory

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        p, c = tensordict.get(P), tensordict.get(C)
        batch = tensordict.batch_size
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            is_init = torch.zeros((*batch, 1), dtype=torch.bool, device=p.device)
        memory = tensordict.get(MEMORY_KEY, None)
        if recurrent_mode():
            if len(batch) != 2:
                raise ValueError(f"sequence mode expects a [B, T] TensorDict, got batch {tuple(batch)}")
            start = memory[:, 0] if memory is not None else self.empty(batch[:1], p.device)
            self._check(start)
            pm, cm, _ = self.sequence(p, c, is_init.squeeze(-1), start)
            tensordict.set(P_MEM, pm)
            tensordict.set(C_MEM, cm)
            return tensordict
        flat = batch.numel()
        memory = self.empty(batch, p.device) if memory is None else memory
        self._check(memory)
        pm, cm, new, _ = self.step(
            p.reshape(flat, *p.shape[len(batch) :]),
            c.reshape(flat, -1),
            memory.reshape(flat),
            is_init.reshape(flat),
        )
        tensordict.set(P_MEM, pm.reshape(p.shape))
        tensordict.set(C_MEM, cm.reshape(c.shape))
        tensordict.set(("next", MEMORY_KEY), new.reshape(batch))
        return tensordict
