"""MemoryVLAPolicy: the whole flow of one policy call, as a TensorDict module.

    images + instruction --encoder--> p, c --memory (reads "memory")--> p~, c~
      --imagination (reads "imagination"; MemoryVLA++)--> p_bar
      --diffusion expert--> ("vla_action", "chunk") --execution--> action

Recurrent state (the memory bank, the chunk history, the imagination latents, the LSTM
baseline's hidden state) is read at the root and written to ``("next", ...)``;
``make_tensordict_primer()`` declares it (TorchRL's ``get_primers_from_module`` and a
``Collector``'s ``auto_register_policy_transforms=True`` find it), and
``env_transforms()`` gives every transform the policy needs. The module holds no hidden
state: the same input TensorDict gives the same output (for a fixed seed). A call whose
input lacks the state raises (an env without the policy's transforms would otherwise give a
policy that silently forgets); ``with policy.stateless():`` starts a fresh state instead.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from safetensors import SafetensorError
from safetensors.torch import load_model, save_model
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import CatFrames, InitTracker, TensorDictPrimer, Transform
from torchrl.modules import LSTMModule, set_recurrent_mode

from mvla_rl.action import ActionNormalizer, ChunkExecutor, DiffusionActionExpert, MacroAction
from mvla_rl.config import PolicyConfig
from mvla_rl.data.atomic import remove_stale, tmp_path
from mvla_rl.encoders import VisionLanguageCognition
from mvla_rl.encoders.tokenizer import BPETokenizer, PromptTokenizer
from mvla_rl.imagination.module import LatentImagination
from mvla_rl.keys import (
    ATTENTION_KEY,
    CHOICE_KEY,
    CHUNK_KEY,
    FORESIGHT_AT_KEY,
    FORESIGHT_KEY,
    FORESIGHT_PAD_KEY,
    IMAGINATION_FEATURES_KEY,
    IMAGINATION_FRAMES_KEY,
    MEMORY_KEY,
)
from mvla_rl.memory import PerceptualCognitiveMemory

CONFIG_FILE, WEIGHTS_FILE, STATS_FILE = "config.json", "model.safetensors", "action_stats.json"
TOKENIZER_FILE = "tokenizer.json"  # the built-in LM's BPE tokeniser (tokenizers' JSON)
FORMAT = "mvla-policy/2"
# format 1: the byte tokeniser and the visual-first LM, before those became switches
_FORMAT1_COGNITION = {"tokenizer": "bytes", "vocab_size": 259, "layout": "visual_first"}
STATE_FIX = (
    "append the policy's transforms to the env (TransformedEnv(env, Compose(*policy.env_transforms()))), "
    "or pass auto_register_policy_transforms=True to the Collector, so that the env carries the state; "
    "for a single call from a fresh episode, add policy.initial_state(td.batch_size) to the input "
    "or call the policy inside `with policy.stateless():`"
)
# sampler(p, c, generator) -> (normalised chunk [B*, T, A], extra outputs {key: [B*, ...]})
Sampler = Callable[[Tensor, Tensor, "torch.Generator | None"], tuple[Tensor, dict]]


def instructions_of(td: TensorDictBase, n: int) -> list[str]:
    """The ``n`` instruction strings of a TensorDict batch, or a clear error."""
    value = td.get("language_instruction", None)
    if value is None:
        raise KeyError(
            "the input has no 'language_instruction': the policy needs an instruction per environment"
        )
    texts = value if isinstance(value, str) else (value.tolist() if hasattr(value, "tolist") else value)
    if isinstance(texts, str):
        texts = [texts] * n
    flat: list = []
    stack = [texts]
    while stack:
        item = stack.pop()
        if isinstance(item, (list, tuple)):
            stack.extend(reversed(item))
        else:
            flat.append(item)
    if len(flat) == 1 and n > 1:
        flat = flat * n
    if len(flat) != n or not all(isinstance(s, str) and s.strip() for s in flat):
        raise ValueError(f"expected {n} non-empty instruction strings, got {flat!r}")
    return flat


def _at_positions(x: Tensor, pos: Tensor) -> Tensor:
    """``x`` [B, T, D] read at window positions ``pos`` [B, T] (-1 reads position 0)."""
    return torch.gather(x, 1, pos.clamp(min=0)[..., None].expand(-1, -1, x.shape[-1]))


class MemoryVLAPolicy(TensorDictModuleBase):
    """MemoryVLA (memory on) or the reactive baseline (memory off), per ``config``."""

    # get_primers_from_module asks the policy, not its parts: one primer for the whole state
    _owns_tensordict_primers = True

    def __init__(
        self,
        config: PolicyConfig,
        seed: int | None = None,
        record_attention: bool = False,
        tokenizer: PromptTokenizer | None = None,
    ):
        super().__init__()
        self.config = config
        self.encoder = VisionLanguageCognition(config, tokenizer)
        history = config.vision.history
        n_tokens = self.encoder.tokens_per_view * len(config.vision.cameras) * history
        pw, cw = self.encoder.perceptual_width, self.encoder.cognitive_width
        # frame stacks: which of the k frames a perceptual token comes from (oldest first)
        self.frame_embedding = nn.Parameter(torch.zeros(history, 1, pw)) if history > 1 else None
        self.memory = (
            PerceptualCognitiveMemory(config.memory, n_tokens, pw, cw, config.execution.compiled)
            if config.memory.enabled
            else None
        )
        self.imagination = (
            LatentImagination(config.imagination, config.vision.image_size, pw, config.execution.compiled)
            if config.imagination.enabled
            else None
        )
        rc = config.recurrent
        self.lstm = (
            LSTMModule(
                input_size=pw + cw,
                hidden_size=rc.hidden,
                num_layers=rc.layers,
                in_keys=["lstm_in", ("lstm", "h"), ("lstm", "c")],
                out_keys=["lstm_out", ("next", "lstm", "h"), ("next", "lstm", "c")],
            )
            if rc.enabled
            else None
        )
        self.lstm_proj = nn.Linear(rc.hidden, cw) if rc.enabled else None
        if self.lstm_proj is not None:  # starts as the reactive network
            nn.init.zeros_(self.lstm_proj.weight)
            nn.init.zeros_(self.lstm_proj.bias)
        pc = config.proprio
        self.state_key = ("observation", pc.key) if pc.enabled else None
        self.proprio = (
            nn.Sequential(nn.Linear(pc.dim, cw), nn.GELU(), nn.Linear(cw, cw)) if pc.enabled else None
        )
        self.state_normalizer = ActionNormalizer(pc.dim) if pc.enabled else None
        self.expert = DiffusionActionExpert(
            config.action, cw, pw, config.execution.compiled, self.encoder.grid
        )
        ac = config.action
        # training only: [perceptual tokens (their mean, or all); cognitive token] -> a clean
        # chunk, the frame's own (aux) or its next decision's (foresight; with
        # foresight_context it also reads the decision frame's encoder tokens)
        reads = (pw if ac.aux_tokens == "mean" else n_tokens * pw) + cw

        def readout_head(weight: float, extra: int = 0, out: int | None = None) -> nn.Module | None:
            if weight == 0:
                return None
            width = reads + extra
            norm = [nn.BatchNorm1d(width)] if ac.readout_norm else []
            out = ac.chunk * ac.action_dim * max(ac.readout_bins, 1) if out is None else out
            return nn.Sequential(*norm, nn.Linear(width, cw), nn.GELU(), nn.Linear(cw, out))

        self.aux_head = readout_head(ac.aux_weight)
        context = {"none": 0, "mean": pw, "all": n_tokens * pw}[ac.foresight_context]
        self.foresight_head = readout_head(ac.foresight_weight, context)
        self.recall_head = readout_head(ac.recall_weight, out=pw)
        self.choice_head = readout_head(ac.choice_weight, out=ac.choice_classes)
        self.choice_embed = nn.Linear(ac.choice_classes, cw) if ac.choice_condition else None
        if self.choice_embed is not None:  # starts as the paper's condition
            nn.init.zeros_(self.choice_embed.weight)
            nn.init.zeros_(self.choice_embed.bias)
        self.normalizer = ActionNormalizer(config.action.action_dim)
        self.executor = ChunkExecutor(config.execution, config.action.chunk, config.action.action_dim)
        self.image_keys = [("observation", cam) for cam in config.vision.cameras]
        state = (self.memory.state_keys if self.memory else []) + self.executor.state_keys
        state += self.imagination.state_keys if self.imagination else []
        state += [("lstm", "h"), ("lstm", "c")] if self.lstm else []
        inputs = [*self.image_keys] + ([self.state_key] if self.state_key else [])
        self.in_keys = [*inputs, "language_instruction", "is_init", *state]
        self.out_keys = ["action", CHUNK_KEY, *[("next", *k) for k in state]]
        self.seed = seed
        self.state_roots = sorted({k[0] for k in state})  # "memory", "execution", ...
        self.record_attention = False
        self.record_memory_attention(record_attention)
        self._stateless = False

    # ---- the policy call -------------------------------------------------------------
    def _images(self, td: TensorDictBase, batch: tuple[int, ...]) -> list[Tensor]:
        n, k = self.config.vision.image_size, self.config.vision.history
        out = []
        for key in self.image_keys:
            img = td.get(key, None)
            if img is None:
                raise KeyError(f"the input has no image at {key!r}")
            if img.dtype != torch.uint8:
                raise TypeError(f"image {key!r} must be uint8 RGB, got {img.dtype}")
            if tuple(img.shape) != (*batch, 3 * k, n, n):
                extra = f" (the last {k} frames stacked on channels, see env_transforms)" if k > 1 else ""
                raise ValueError(
                    f"image {key!r} must have shape {(*batch, 3 * k, n, n)}{extra}, got {tuple(img.shape)}"
                )
            out.append(img.reshape(-1, 3, n, n))  # k frames per row: [B* k, 3, H, W]
        return out

    def inputs(self, td: TensorDictBase) -> tuple[list[Tensor], list[str]]:
        """Checked images (one flat uint8 [B* k, 3, H, W] per camera, k = vision.history)
        and the B* instructions of ``td``."""
        batch = tuple(td.batch_size)
        return self._images(td, batch), instructions_of(td, int(torch.Size(batch).numel()))

    def encode(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Perceptual [B*, N, d_p] and cognitive [B*, d_c] tokens of a flat view of ``td``."""
        return self._encode(*self.inputs(td))

    def _encode(self, images: list[Tensor], texts: list[str]) -> tuple[Tensor, Tensor]:
        k = self.config.vision.history
        if k == 1:
            return self.encoder(images, texts)
        p, c = self.encoder(images, texts, frames=k)  # every frame's perceptual tokens, the newest's c
        p = (p.view(len(texts), k, *p.shape[1:]) + self.frame_embedding).flatten(1, 2)
        return p, c

    def _with_state(self, td: TensorDictBase, c: Tensor) -> Tensor:
        """c [B*, d_c] plus the MLP of the normalised robot state (proprio on), else c."""
        if self.proprio is None:
            return c
        dim = self.config.proprio.dim
        state = td.get(self.state_key, None)
        if state is None:
            raise KeyError(
                f"the input has no robot state at {self.state_key!r}: this policy reads it "
                "(proprio.enabled; train with proprio.enabled=false for images only)"
            )
        if tuple(state.shape) != (*td.batch_size, dim):
            raise ValueError(
                f"robot state {self.state_key!r} must have shape {(*td.batch_size, dim)}, "
                f"got {tuple(state.shape)}"
            )
        if not torch.isfinite(state).all():
            raise ValueError(
                f"robot state {self.state_key!r} has non-finite values: the env or the data gave NaN/inf"
            )
        return c + self.proprio(self.state_normalizer.normalize(state.reshape(-1, dim).float()))

    def _newest(self, image: Tensor) -> Tensor:
        """The newest frame of each row of a flat [B* k, 3, H, W] camera batch (for imagination)."""
        k = self.config.vision.history
        return image if k == 1 else image.view(-1, k, *image.shape[1:])[:, -1]

    def _generator(self, device: torch.device) -> torch.Generator | None:
        if self.seed is None:
            return None
        return torch.Generator(device=device).manual_seed(self.seed)

    def _temporal(
        self,
        tensordict: TensorDictBase,
        is_init: Tensor,
        need: Tensor | None = None,
        write: bool = False,
        start: TensorDictBase | None = None,
        sequence: bool = False,
        encoded: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor, dict[str, TensorDictBase]]:
        """The tokens that condition the expert (p_bar [B*, N, d_p], c~ [B*, d_c]): encoder,
        memory, imagination, LSTM and robot state, in that order, in one of two modes (as
        TorchRL's ``LSTMModule`` has one module for both):

        - step mode (rollouts): a flat view of ``tensordict`` with its stored recurrent
          state; ``write`` also sets the states' ``("next", ...)`` entries (the bank only
          where ``need``: open loop writes per chunk);
        - ``sequence`` mode (training): ``tensordict`` [B, T] in time order from ``start``
          [B] (None: empty), ``is_init`` [B, T]. Returns the final states too (detached).

        ``encoded``: the encoder's (p, c) of these inputs where the caller has them.
        """
        batch = tuple(tensordict.batch_size)
        flat = int(torch.Size(batch).numel())
        device = is_init.device
        images, texts = self.inputs(tensordict)
        p, c = self._encode(images, texts) if encoded is None else encoded
        final: dict[str, TensorDictBase] = {}
        if self.memory is not None:
            if sequence:
                b, t = batch
                first = self.memory.empty((b,), p.device) if start is None else start[MEMORY_KEY]
                self.memory._check(first)
                p, c, final[MEMORY_KEY] = self.memory.sequence(
                    p.view(b, t, *p.shape[1:]), c.view(b, t, -1), is_init, first, tensordict.get("step", None)
                )
                p, c = p.flatten(0, 1), c.flatten(0, 1)
            else:
                p, c = self._memory_step(tensordict, p, c, is_init, need, write)
        if self.imagination is not None:
            if sequence:  # every frame imagines (refresh 1) in training
                p = self.imagination.integration(p, self._imagine_frames(tensordict, images, texts))
            else:
                state = self._state(tensordict, "imagination", lambda: self.imagination.empty(batch, device))
                if write:
                    p, new_imagination, _ = self.imagination.step(
                        p, self._newest(images[0]), texts, state.reshape(flat), is_init
                    )
                    tensordict.set(("next", "imagination"), new_imagination.reshape(batch))
                else:  # the stored latents the action was computed with
                    p = self.imagination.integration(p, state.reshape(flat)["latents"])
        if self.lstm is not None:
            if sequence:  # BPTT within the window
                b, t = batch
                # in sequence mode LSTMModule starts each segment (t = 0 and every is_init) from
                # the state stored there: the carried state at t = 0 unless the episode starts, else 0
                first = self._lstm_empty((b, t), p.device)
                if start is not None:
                    keep = (~is_init[:, 0]).view(b, 1, 1)
                    first[:, 0] = start["lstm"].apply(lambda x: torch.where(keep, x, torch.zeros_like(x)))
                with set_recurrent_mode(True):
                    c_seq, nxt = self._recurrent(
                        p.view(b, t, *p.shape[1:]), c.view(b, t, -1), is_init[..., None], first
                    )
                c = c_seq.flatten(0, 1)
                final["lstm"] = nxt[:, -1].detach()
            else:
                state = self._state(tensordict, "lstm", lambda: self._lstm_empty(batch, device))
                c, new_lstm = self._recurrent(p, c, is_init[:, None], state.reshape(flat))
                if write:
                    tensordict.set(("next", "lstm"), new_lstm.reshape(batch))
        return p, self._with_state(tensordict, c), final

    def _memory_step(
        self,
        tensordict: TensorDictBase,
        p: Tensor,
        c: Tensor,
        is_init: Tensor,
        need: Tensor | None,
        write: bool,
    ) -> tuple[Tensor, Tensor]:
        """Step mode's retrieval from the stored bank (and, with ``write``, its update)."""
        batch = tuple(tensordict.batch_size)
        memory = self._state(tensordict, MEMORY_KEY, lambda: self.memory.empty(batch, p.device))
        self.memory._check(memory)
        memory = memory.reshape(int(torch.Size(batch).numel()))
        p_mem, c_mem, new_memory, attention = self.memory.step(
            p, c, memory, is_init, need_weights=self.record_attention and write
        )
        if write:
            if need is not None and not need.all():
                new_memory = torch.where(need, new_memory, memory)
            tensordict.set(("next", MEMORY_KEY), new_memory.reshape(batch))
            if attention is not None:
                tensordict.set(ATTENTION_KEY, attention.reshape(batch))
        return p_mem, c_mem

    def _imagine_frames(self, batch: TensorDictBase, images: list[Tensor], texts: list[str]) -> Tensor:
        """Training's imagination latents of every frame of a [B, T] batch: from its cached
        world-model features, else the world model run on each frame's last P+1 frames."""
        cached = batch.get(IMAGINATION_FEATURES_KEY, None)
        if cached is not None and self.config.imagination.trainable_world_model:
            raise ValueError("cached imagination features need a frozen world model")
        feats = None if cached is None else [cached[f"f{i}"].flatten(0, 1) for i in range(len(cached.keys()))]
        frames = None
        if feats is None:  # the world model runs: it reads each frame's last P+1 frames
            frames = batch.get(IMAGINATION_FRAMES_KEY, None)
            if frames is not None:
                frames = frames.flatten(0, 1)
            elif self.config.imagination.world_model.past_frames == 0:
                frames = self._newest(images[0])[:, None]
            else:
                raise KeyError(
                    f"MemoryVLA++ without cached features needs {IMAGINATION_FRAMES_KEY!r} "
                    "[B, T, P+1, 3, H, W] (each frame's last P+1 frames; BatchBuilder adds it)"
                )
        return self.imagination.imagine(frames, texts, feats)

    def temporal_tokens(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """p_bar [B*, N, d_p], c~ [B*, d_c] (with the robot state, proprio on) of a batch
        from its stored recurrent state (as the action was computed; nothing written). For
        RL losses and critics."""
        flat = int(torch.Size(tensordict.batch_size).numel())
        device = tensordict.device or next(self.parameters()).device
        is_init = tensordict.get("is_init", None)
        is_init = (
            torch.zeros(flat, dtype=torch.bool, device=device) if is_init is None else is_init.reshape(flat)
        )
        self._check_state(tensordict, stateless=False)
        return self._temporal(tensordict, is_init)[:2]

    def _state(self, td: TensorDictBase, root: str, empty: Callable[[], TensorDictBase]) -> TensorDictBase:
        """The recurrent state ``td[root]``, or a fresh one (only reached under ``stateless()``)."""
        state = td.get(root, None)
        return empty() if state is None else state

    def _check_state(self, td: TensorDictBase, stateless: bool) -> None:
        """Raise unless ``td`` holds every recurrent state the policy reads (or ``stateless``)."""
        missing = [root for root in self.state_roots if root not in td.keys()]
        if missing and not stateless:
            raise KeyError(
                f"the input has no recurrent state {missing}: without it every call starts from an "
                f"empty memory and the policy forgets. To carry it, {STATE_FIX}"
            )

    @contextmanager
    def stateless(self) -> Iterator[MemoryVLAPolicy]:
        """Calls inside start from a fresh (empty) recurrent state where the input has none,
        as at an episode's first step; for one-off calls, never for rollouts."""
        before, self._stateless = self._stateless, True
        try:
            yield self
        finally:
            self._stateless = before

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The ``TensorDictPrimer`` of the policy's whole recurrent state (zeros: a fresh
        episode), as TorchRL's recurrent modules give: ``get_primers_from_module(policy)``
        and collectors' auto-registration use it."""
        return TensorDictPrimer(self.state_spec(), expand_specs=True)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.act(tensordict)

    def act(self, tensordict: TensorDictBase, sampler: Sampler | None = None) -> TensorDictBase:
        """The policy call. ``sampler(p, c, generator)`` replaces DDIM's deterministic
        sampling (RL exploration, ``mvla_rl.rl.DPPOActor``) and may write extra outputs."""
        self._check_state(tensordict, self._stateless)
        batch = tuple(tensordict.batch_size)
        flat = int(torch.Size(batch).numel())
        device = tensordict.device or next(self.parameters()).device
        is_init = tensordict.get("is_init", None)
        is_init = (
            torch.zeros(flat, dtype=torch.bool, device=device) if is_init is None else is_init.reshape(flat)
        )
        exec_state = tensordict.get("execution", None)
        exec_state = self.executor.empty(batch, device) if exec_state is None else exec_state
        exec_state = exec_state.reshape(flat)
        need = self.executor.needs_chunk(exec_state, is_init)
        p, c, _ = self._temporal(tensordict, is_init, need, write=True)
        c = self.expert_condition(p, c)
        if sampler is None:
            normalised = self.expert.sample(p, c, self._generator(p.device))
        else:
            normalised, extra = sampler(p, c, self._generator(p.device))
            for key, value in extra.items():
                tensordict.set(key, value.reshape(*batch, *value.shape[1:]))
        chunk = self.normalizer.unnormalize(normalised)
        action, new_exec = self.executor.step(exec_state, chunk, is_init, need)
        if not torch.isfinite(action).all():
            raise FloatingPointError("the policy produced non-finite actions (are the weights corrupt?)")
        tensordict.set(CHUNK_KEY, chunk.reshape(*batch, *chunk.shape[1:]))
        tensordict.set("action", action.reshape(*batch, *action.shape[1:]))
        if self.executor.state_keys:
            tensordict.set(("next", "execution"), new_exec.reshape(batch))
        return tensordict

    def record_memory_attention(self, on: bool = True) -> MemoryVLAPolicy:
        """Write each call's retrieval attention to ``("vla_features", "memory_attention")``
        (for the memory-attention figure); off by default, it costs the attention weights."""
        if on and self.memory is None:
            raise ValueError("record_attention needs the memory bank (memory.enabled=True)")
        self.record_attention = on
        if on and ATTENTION_KEY not in self.out_keys:
            self.out_keys.append(ATTENTION_KEY)
        elif not on and ATTENTION_KEY in self.out_keys:
            self.out_keys.remove(ATTENTION_KEY)
        return self

    def _lstm_empty(self, batch: tuple[int, ...], device: torch.device) -> TensorDict:
        return self.state_spec()["lstm"].zero().expand(*batch).clone().to(device)

    def _recurrent(
        self, p: Tensor, c: Tensor, is_init: Tensor, state: TensorDictBase
    ) -> tuple[Tensor, TensorDict]:
        """c + proj(LSTM([mean(p); c])): step mode on [B] or, under recurrent mode, [B, T]."""
        x = torch.cat([p.mean(-2), c], -1)
        td = TensorDict({"lstm_in": x, "is_init": is_init, "lstm": state}, batch_size=x.shape[:-1])
        out = self.lstm(td)
        return c + self.lstm_proj(out["lstm_out"]), out["next", "lstm"]

    # ---- training ----------------------------------------------------------------------
    def loss(
        self, batch: TensorDictBase, state: TensorDictBase | None = None
    ) -> tuple[Tensor, TensorDict | None]:
        """Diffusion BC loss on a [B, T] batch in time order (memory in sequence mode), plus
        ``action.aux_weight`` times the auxiliary head's and ``action.foresight_weight`` times
        the foresight head's read-out loss (``readout_loss``) and ``action.recall_weight``
        times the recall head's (``recall_loss``) where it has them.

        Reads images, instructions, ``is_init``, ``("vla_action", "chunk")`` [B, T, chunk, A]
        (raw actions) and optionally ``action_is_pad`` [B, T, chunk], ``step`` [B, T] (the
        frames' episode steps, the memory entries' timesteps; else one per frame) and
        ``imagination_features`` (``{"f0": [B, T, K, C, H, W], ...}``, precomputed by
        ``imagination.cache``: the world model is then not run) or else
        ``imagination_frames`` [B, T, P+1, 3, H, W] (each frame's last P+1 frames, for the
        world model), ``("vla_action", "noise")`` [B, T, repeat, chunk, A] with
        ``("vla_action", "tau")`` [B, T, repeat] (fixed diffusion draws), ``loss_weight``
        [B, T] (per-frame weights, e.g. keyframe weights; else uniform).
        ``state [B]``: the recurrent state (``memory`` and/or ``lstm``) before the first
        step (stream sampling carries it between optimiser steps); empty if None. Returns
        the loss and the final state (detached), or None for a stateless policy.
        """
        if batch.ndim != 2:
            raise ValueError(f"loss expects a [B, T] TensorDict, got batch {tuple(batch.batch_size)}")
        b, t = batch.batch_size
        is_init = batch.get("is_init", torch.zeros(b, t, 1, dtype=torch.bool)).reshape(b, t)
        ac = self.config.action
        needs_encoded = ac.foresight_context != "none" or self.recall_head is not None
        encoded = self._encode(*self.inputs(batch)) if needs_encoded else None
        p, c, final = self._temporal(batch, is_init, start=state, sequence=True, encoded=encoded)
        target = self.normalizer.normalize(batch.get(CHUNK_KEY)).flatten(0, 1)
        pad = batch.get("action_is_pad", None)
        pad = pad.flatten(0, 1) if pad is not None else None
        noise, tau = batch.get(("vla_action", "noise"), None), batch.get(("vla_action", "tau"), None)
        if noise is not None:
            noise, tau = noise.flatten(0, 1), tau.flatten(0, 1)
        weight = batch.get("loss_weight", None)
        weight = weight.flatten(0, 1) if weight is not None else None
        carry = TensorDict(final, batch_size=[b]) if final else None
        logits, choice = None, None
        if self.choice_head is not None:
            logits, choice = self.choice_logits(p, c), batch.get(CHOICE_KEY, None)
            if choice is None:
                raise ValueError(
                    f"action.choice_weight={ac.choice_weight} needs the batch's {CHOICE_KEY} "
                    "(mvla_rl.training.imitation.BatchBuilder writes it)"
                )
            choice = choice.flatten(0, 1)
        taught = choice if ac.choice_teacher else None
        condition = self.expert_condition(p, c, logits, taught)
        loss = self.expert.loss(p, condition, target, pad, noise, tau, weight)
        if self.aux_head is not None:
            loss = loss + ac.aux_weight * self.readout_loss(self.aux_head, p, c, target, pad, weight)
        if self.foresight_head is not None:
            ahead = batch.get(FORESIGHT_KEY, None)
            if ahead is None:
                raise ValueError(
                    f"action.foresight_weight={ac.foresight_weight} needs the batch's {FORESIGHT_KEY} "
                    f"and {FORESIGHT_PAD_KEY} (mvla_rl.training.imitation.BatchBuilder writes them)"
                )
            ahead_pad = batch.get(FORESIGHT_PAD_KEY).flatten(0, 1)
            ahead = self.normalizer.normalize(ahead).flatten(0, 1)
            context = None
            if ac.foresight_context != "none":
                at = batch.get(FORESIGHT_AT_KEY, None)
                if at is None:
                    raise ValueError(
                        f"action.foresight_context={ac.foresight_context} needs the batch's "
                        f"{FORESIGHT_AT_KEY} (mvla_rl.training.imitation.BatchBuilder writes it)"
                    )
                context = self.decision_context(encoded[0].view(b, t, *encoded[0].shape[1:]), at)
                ahead_pad = ahead_pad | (at < 0).flatten()[:, None]
            loss = loss + ac.foresight_weight * self.readout_loss(
                self.foresight_head, p, c, ahead, ahead_pad, context=context
            )
        if self.recall_head is not None:
            loss = loss + ac.recall_weight * self.recall_loss(p, c, encoded[0], is_init)
        if self.choice_head is not None:
            loss = loss + ac.choice_weight * self.choice_loss(logits, choice)
        return loss, carry

    def choice_logits(self, p: Tensor, c: Tensor) -> Tensor:
        """The choice head's logits [B*, choice_classes] over the decision's places, from the
        tokens the DiT reads (p [B*, N, d_p], c [B*, d_c])."""
        return self.choice_head(self._readout_input(p, c))

    def choice_loss(self, logits: Tensor, choice: Tensor) -> Tensor:
        """The choice head's cross-entropy: its ``logits`` [B*, K] of every frame (its
        standardisation is over them all, as at inference) against ``choice`` [B*], averaged
        over the frames whose choice is a place (>= 0: decision frames); 0 where none is."""
        keep = choice >= 0
        if not keep.any():
            return logits.sum() * 0.0
        return F.cross_entropy(logits[keep], choice[keep])

    def expert_condition(
        self, p: Tensor, c: Tensor, logits: Tensor | None = None, taught: Tensor | None = None
    ) -> Tensor:
        """The cognitive token the DiT reads [B*, d_c]: c, plus with ``action.choice_condition``
        the choice head's probabilities (of ``logits`` where given, else computed from p, c;
        detached: the head stays a classifier of the choice) embedded. ``taught`` [B*]
        (``action.choice_teacher``, training): where >= 0 (a decision frame's place) that
        place's one-hot replaces the probabilities."""
        if self.choice_embed is None:
            return c
        logits = self.choice_logits(p, c) if logits is None else logits
        probs = logits.detach().softmax(-1)
        if taught is not None:
            one_hot = F.one_hot(taught.clamp(min=0), probs.shape[-1]).to(probs.dtype)
            probs = torch.where((taught >= 0)[:, None], one_hot, probs)
        return c + self.choice_embed(probs)

    def recall_loss(self, p: Tensor, c: Tensor, encoded: Tensor, is_init: Tensor) -> Tensor:
        """The recall head's MSE: from the tokens the DiT reads (p [B*T, N, d_p], c [B*T,
        d_c]) at each frame after its episode's first frame in the window (``is_init`` [B,
        T] marks first frames), that first frame's encoder tokens' mean (``encoded`` [B*T,
        N, d_p]), detached and standardised per feature over the batch (the cue is a small
        variation on a common part); 0 where no frame has one."""
        b, t = is_init.shape
        pos = torch.arange(t, device=is_init.device).expand(b, t)
        first = torch.where(is_init, pos, torch.full_like(pos, -1)).cummax(1).values  # [B, T]
        keep = ((first >= 0) & (first < pos)).flatten()
        if not keep.any():
            return p.sum() * 0.0
        target = _at_positions(encoded.detach().mean(1).view(b, t, -1), first).flatten(0, 1)[keep]
        target = (target - target.mean(0)) / (target.std(0, correction=0) + 1e-5)
        pred = self.recall_head(self._readout_input(p, c)[keep])
        return (pred - target).pow(2).mean()

    def decision_context(self, encoded: Tensor, at: Tensor) -> Tensor:
        """The foresight head's context [B*T, d_p] (``foresight_context=mean``: the tokens'
        mean) or [B*T, N * d_p] (``all``): for each frame of a window, the encoder's
        perceptual tokens ``encoded`` [B, T, N, d_p] at the window position ``at`` [B, T] of
        its next decision (zeros where -1: not in the window)."""
        seen = encoded.mean(2) if self.config.action.foresight_context == "mean" else encoded.flatten(2)
        return (_at_positions(seen, at) * (at >= 0)[..., None].to(seen.dtype)).flatten(0, 1)

    def _readout_input(self, p: Tensor, c: Tensor, context: Tensor | None = None) -> Tensor:
        """What a read-out head reads [B*, F]: the perceptual tokens p [B*, N, d_p] (their
        mean, or all flattened: ``action.aux_tokens``), c [B*, d_c] and ``context``, if any."""
        seen = p.mean(1) if self.config.action.aux_tokens == "mean" else p.flatten(1)
        return torch.cat([seen, c] + ([context] if context is not None else []), -1)

    def aux_chunk(
        self, p: Tensor, c: Tensor, head: nn.Module | None = None, context: Tensor | None = None
    ) -> Tensor:
        """A read-out head's normalised chunk [B*, chunk, A] (the auxiliary head's unless
        ``head``) from the tokens the DiT reads: p [B*, N, d_p] (their mean, or all
        flattened: ``action.aux_tokens``), c [B*, d_c], and for the foresight head with
        ``action.foresight_context`` its ``context`` (``decision_context``)."""
        bins = self.config.action.readout_bins
        out = self._readout(p, c, self.aux_head if head is None else head, context)
        return out.softmax(-1) @ torch.linspace(-1, 1, bins, device=out.device) if bins else out

    def _readout(self, p: Tensor, c: Tensor, head: nn.Module, context: Tensor | None) -> Tensor:
        """An action read-out head's output: the chunk [B*, chunk, A], or with
        ``action.readout_bins`` K its logits over the bins [B*, chunk, A, K]."""
        ac = self.config.action
        wants = head is self.foresight_head and ac.foresight_context != "none"
        if wants != (context is not None):
            raise ValueError(
                "the foresight head with action.foresight_context reads a context (decision_context), "
                "and no other head does"
            )
        shape = (len(c), ac.chunk, ac.action_dim) + ((ac.readout_bins,) if ac.readout_bins else ())
        return head(self._readout_input(p, c, context)).view(shape)

    def readout_loss(
        self,
        head: nn.Module,
        p: Tensor,
        c: Tensor,
        target: Tensor,
        pad: Tensor | None,
        weight: Tensor | None = None,
        context: Tensor | None = None,
    ) -> Tensor:
        """A read-out head's masked MSE: ``aux_chunk(p, c, head, context)`` regresses the
        normalised clean chunk ``target`` [B*, chunk, A]; with ``action.readout_bins`` K, the
        cross-entropy of its logits against each target value's nearest of K bins over
        [-1, 1]. ``pad`` [B*, chunk] and ``weight`` [B*] as in the diffusion loss (0 where
        every step is padded)."""
        bins = self.config.action.readout_bins
        if bins:
            logits = self._readout(p, c, head, context)
            label = ((target.clamp(-1, 1) + 1) * (bins - 1) / 2).round().long()
            err = F.cross_entropy(logits.flatten(0, -2), label.flatten(), reduction="none")
            err = err.view(target.shape).mean(-1)
        else:
            err = (self.aux_chunk(p, c, head, context) - target).pow(2).mean(-1)
        keep = torch.ones_like(err) if pad is None else (~pad).to(err.dtype)
        if weight is not None:
            keep = keep * weight.to(err.dtype)[:, None]
        return (err * keep).sum() / keep.sum().clamp(min=1e-8)

    # ---- TorchRL plumbing --------------------------------------------------------------
    def state_spec(self) -> Composite:
        spec = self.executor.primer()
        if self.memory is not None:
            spec.update(self.memory.primer())
        if self.imagination is not None:
            spec.update(self.imagination.primer())
        if self.lstm is not None:
            rc = self.config.recurrent
            spec.update(
                Composite(
                    lstm=Composite(h=Unbounded((rc.layers, rc.hidden)), c=Unbounded((rc.layers, rc.hidden)))
                )
            )
        return spec

    def env_transforms(self) -> list[Transform]:
        """Append these to an env so that rollouts and collectors carry the policy's state
        (and, with ``vision.history = k > 1``, stack each camera's last k frames). In
        ``chunk`` execution a ``MacroAction`` (TorchRL's ``MultiAction``) comes first: it
        runs the macro action's k steps in the env (rewards summed, the rest skipped once
        an env is done; the frames of all but the last not rendered where the env can), and the
        transforms after it see one step per policy call."""
        out: list[Transform] = []
        if self.config.execution.mode == "chunk":
            out.append(MacroAction())
        out.append(InitTracker())
        if self.state_spec().keys():
            out.append(self.make_tensordict_primer())
        k = self.config.vision.history
        if k > 1:
            out.append(CatFrames(N=k, dim=-3, in_keys=list(self.image_keys)))
        return out

    def initial_state(self, batch: tuple[int, ...] = ()) -> TensorDict:
        return self.state_spec().zero().expand(*batch).clone()

    # ---- checkpoints -------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> Path:
        """config.json + model.safetensors + action_stats.json (+ tokenizer.json for the
        built-in LM's BPE), written atomically."""
        directory = Path(directory)
        remove_stale(directory)  # what killed writers (and an earlier try) left behind
        tmp = tmp_path(directory)
        tmp.mkdir(parents=True)
        (tmp / CONFIG_FILE).write_text(
            json.dumps({"format": FORMAT, "config": self.config.to_dict()}, indent=1)
        )
        stats = {"low": self.normalizer.low.tolist(), "high": self.normalizer.high.tolist()}
        (tmp / STATS_FILE).write_text(json.dumps(stats, indent=1))
        save_model(self, str(tmp / WEIGHTS_FILE))
        tokenizer = getattr(self.encoder.cognition, "tokenizer", None)
        if isinstance(tokenizer, BPETokenizer):
            (tmp / TOKENIZER_FILE).write_text(tokenizer.to_str())
        if directory.exists():
            shutil.rmtree(directory)
        os.rename(tmp, directory)
        return directory

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, config_overrides: dict[str, dict] | None = None, **kwargs: Any
    ) -> MemoryVLAPolicy:
        """Load a checkpoint; ``config_overrides`` changes config fields that do not change
        the weights (e.g. ``{"execution": {"mode": "open_loop"}}``)."""
        directory = Path(directory)
        for name in (CONFIG_FILE, WEIGHTS_FILE):
            if not (directory / name).exists():
                raise FileNotFoundError(f"{directory} is not a policy checkpoint: {name} is missing")
        try:
            meta = json.loads((directory / CONFIG_FILE).read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{directory / CONFIG_FILE} is corrupt: {e}") from e
        if (
            isinstance(meta, dict)
            and meta.get("format") == "mvla-policy/1"
            and isinstance(meta.get("config"), dict)
        ):
            cognition = dict(meta["config"].get("cognition", {}))
            cognition["max_prompt_tokens"] = cognition.pop("max_prompt_bytes", 128)
            meta = {
                "format": FORMAT,
                "config": {**meta["config"], "cognition": {**_FORMAT1_COGNITION, **cognition}},
            }
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
            raise ValueError(
                f"{directory / CONFIG_FILE}: unknown checkpoint format {found!r} (expected {FORMAT})"
            )
        config = meta.get("config")
        if not isinstance(config, dict):
            raise ValueError(f"{directory / CONFIG_FILE} has no 'config' object: the checkpoint is damaged")
        for section, values in (config_overrides or {}).items():
            config = {**config, section: {**config.get(section, {}), **values}}
        try:
            pcfg = PolicyConfig.from_dict(config)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{directory / CONFIG_FILE} holds an invalid policy config: {e}") from e
        if pcfg.cognition.tokenizer == "bpe" and not pcfg.cognition.lm_path:
            if not (directory / TOKENIZER_FILE).exists():
                raise FileNotFoundError(
                    f"{directory} is not a policy checkpoint: {TOKENIZER_FILE} (its LM's tokeniser) "
                    "is missing"
                )
            kwargs["tokenizer"] = BPETokenizer.from_str(
                (directory / TOKENIZER_FILE).read_text(), pcfg.cognition.max_prompt_tokens
            )
        policy = cls(pcfg, **kwargs)
        try:
            missing, unexpected = load_model(policy, str(directory / WEIGHTS_FILE), strict=False)
        except (SafetensorError, OSError, RuntimeError) as e:
            raise ValueError(
                f"{directory / WEIGHTS_FILE} is corrupt or does not match its config: {e}"
            ) from e
        if missing or unexpected:
            raise ValueError(
                f"{directory / WEIGHTS_FILE} does not match its config: missing {sorted(missing)[:5]}, "
                f"unexpected {sorted(unexpected)[:5]}"
            )
        return policy

    def num_parameters(self) -> dict[str, int]:
        parts: dict[str, nn.Module] = {
            "vision (DINO-style)": self.encoder.dino,
            "vision (SigLIP-style)": self.encoder.siglip,
            "perceptual SE bottleneck": self.encoder.perception,
            "cognitive LM": self.encoder.cognition,
            "action expert (DiT)": self.expert,
        }
        if self.memory is not None:
            parts["memory (retrieval + gates)"] = self.memory
        if self.proprio is not None:
            parts["robot-state MLP"] = self.proprio
        if self.aux_head is not None:
            parts["auxiliary head (training only)"] = self.aux_head
        if self.lstm is not None:
            parts["LSTM baseline"] = nn.ModuleList([self.lstm, self.lstm_proj])
        if self.imagination is not None:
            parts["world model (frozen)"] = self.imagination.world_model
            parts["imagination FPN + former + integration"] = nn.ModuleList(
                [self.imagination.fpn, self.imagination.former, self.imagination.integration]
            )
        return {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}
