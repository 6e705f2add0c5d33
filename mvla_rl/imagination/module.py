"""Imagination as TorchRL recurrent state (MemoryVLA++).

Per call: (every ``refresh`` calls, or on ``is_init``) the frozen world model partially
denoises from seeded noise, its multi-scale features go through the FPN and the
imagination former to ``z_img [K, N_q, d_p]``, which is carried under ``"imagination"``
(read at the root, written to ``("next", "imagination")``, declared by the policy's
primer). The world model also reads the ``past_frames`` frames before the current one:
their autoencoder latents are carried in the same state (``("imagination", "past")``
[P, C, h, w], filled with the current frame's on ``is_init`` as ``CatFrames`` pads) and
shift every call, so each frame is encoded once, not P+1 times. A frame is encoded only
when a refresh will read it: at a refresh, and in the P calls before one the age
predicts (with ``refresh`` 1: every call, one frame). Memory-guided integration then
turns the memory-augmented perceptual tokens p~ into p_bar. The cognitive token passes
on unchanged.
"""

from __future__ import annotations

import dataclasses
from contextlib import AbstractContextManager

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from mvla_rl.compiled import Backend, CompiledCall
from mvla_rl.config import ImaginationConfig
from mvla_rl.imagination.features import FeaturePyramid
from mvla_rl.imagination.former import ImaginationFormer
from mvla_rl.imagination.integration import MemoryGuidedIntegration
from mvla_rl.imagination.pipeline import WorldModelPipeline
from mvla_rl.imagination.world_model import LatentVideoWorldModel


class _Head(nn.Module):
    """The FPN and the former over the world model's features as flat tensor arguments."""

    def __init__(self, fpn: FeaturePyramid, former: ImaginationFormer):
        super().__init__()
        self.fpn, self.former = fpn, former

    def forward(self, *features: Tensor) -> Tensor:
        return self.former(self.fpn(list(features)))


class LatentImagination(nn.Module):
    def __init__(self, cfg: ImaginationConfig, image_size: int, width: int, compiled: Backend = "eager"):
        """``compiled``: how inference runs the world model and the head (``mvla_rl.compiled``)."""
        super().__init__()
        self.cfg = cfg
        wcfg = cfg.world_model
        if wcfg.image_size not in (None, image_size):
            raise ValueError(
                f"imagination.world_model.image_size={wcfg.image_size} but the policy sees "
                f"{image_size} px frames (vision.image_size): leave it unset (None) or make them equal"
            )
        self.world_model = LatentVideoWorldModel(dataclasses.replace(wcfg, image_size=image_size), compiled)
        self.world_model.requires_grad_(cfg.trainable_world_model)
        self.pipeline = WorldModelPipeline(self.world_model)
        self.fpn = FeaturePyramid(self.world_model.feature_channels, width, cfg.tokens)
        self.former = ImaginationFormer(cfg.world_model.horizon, cfg.queries, width, cfg.heads)
        self.integration = MemoryGuidedIntegration(width, cfg.heads, cfg.integration)
        # a rollout's calls of the two, traced per input shape (mvla_rl.compiled)
        self.head = CompiledCall(
            _Head(self.fpn, self.former), compiled, owner=self, field="execution.compiled"
        )
        self.integrate = CompiledCall(self.integration, compiled, field="execution.compiled")
        self.state_keys = [("imagination", "latents"), ("imagination", "age"), ("imagination", "valid")]
        spec = {
            "latents": Unbounded((cfg.world_model.horizon, cfg.queries, width)),
            "age": Unbounded((1,), dtype=torch.int64),
            "valid": Unbounded((1,), dtype=torch.bool),
        }
        if cfg.world_model.past_frames > 0:
            self.state_keys.append(("imagination", "past"))
            wm = self.world_model
            latent = (wm.cfg.latent_channels, wm.latent_size, wm.latent_size)
            spec["past"] = Unbounded((cfg.world_model.past_frames, *latent))
        self._spec = Composite(imagination=Composite(spec))

    def primer(self) -> Composite:
        return self._spec.clone()

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The ``TensorDictPrimer`` that declares the imagination state in an env's specs."""
        return TensorDictPrimer(self.primer(), expand_specs=True)

    def empty(self, batch: tuple[int, ...], device: torch.device | str = "cpu") -> TensorDict:
        return self._spec["imagination"].zero().expand(*batch).clone().to(device)

    def features(self, frames: Tensor, instructions: list[str]) -> list[Tensor]:
        """The world model's multi-scale features of the last frames (uint8 [B, P+1, 3, H, W],
        the current one last), from the seeded noise sample: fixed per frame while the
        world model is frozen."""
        with self._grad():
            return self.latent_features(self.world_model.condition(frames), instructions)

    def latent_features(self, zc: Tensor, instructions: list[str]) -> list[Tensor]:
        """``features`` from the frames' latents zc [B, (P+1) C, h, w] (see ``condition``)."""
        generator = torch.Generator(device=zc.device).manual_seed(self.cfg.noise_seed)
        with self._grad():
            return self.pipeline.latent_features(zc, instructions, self.cfg.denoise_steps, generator)

    def _grad(self) -> AbstractContextManager:
        """Gradients through the world model only when it trains (the paper freezes it)."""
        return torch.set_grad_enabled(self.cfg.trainable_world_model and torch.is_grad_enabled())

    def imagine(
        self, frames: Tensor | None, instructions: list[str], features: list[Tensor] | None = None
    ) -> Tensor:
        """z_img [B, K, N_q, d] from the last frames [B, P+1, 3, H, W] and instructions, or
        from their precomputed ``features`` (see ``imagination.cache``)."""
        if features is None:
            features = self.features(frames, instructions)
        return self.former(self.fpn(features))

    def step(
        self, p: Tensor, image: Tensor, instructions: list[str], state: TensorDictBase, is_init: Tensor
    ) -> tuple[Tensor, TensorDict, Tensor]:
        """Flat batch, the current frames uint8 [B, 3, H, W]: (p_bar [B, N, d], new state
        [B], refreshed [B] bool)."""
        n, pf = self.cfg.refresh, self.cfg.world_model.past_frames
        age = state["age"].squeeze(-1)
        fresh_state = is_init | ~state["valid"].squeeze(-1)
        refresh = fresh_state | (age >= n)
        new_age = torch.where(refresh, torch.ones_like(age), age + 1)
        # a frame is encoded if a refresh reads it: this one, or (as a past frame) one that
        # the age predicts within the next P calls (the call j ahead has age new_age + j - 1)
        z = self._encode(image, refresh | (n - new_age < pf))  # [B, C, h, w]
        frames = z[:, None]
        new = {"age": new_age[:, None], "valid": torch.ones_like(state["valid"])}
        if pf > 0:
            past = state["past"]
            if past.shape[1:] != (pf, *z.shape[1:]):
                raise ValueError(
                    f"imagination state 'past' must hold the last {pf} frames' latents "
                    f"{(pf, *z.shape[1:])} per env, got {tuple(past.shape[1:])}"
                )
            past = torch.where(fresh_state.view(-1, 1, 1, 1, 1), frames.expand_as(past), past)
            frames = torch.cat([past, frames], 1)  # [B, P+1, C, h, w], oldest first
            new["past"] = frames[:, 1:].detach()
        latents = state["latents"]
        if refresh.any():
            rows = refresh.nonzero().squeeze(-1)
            feats = self.latent_features(frames[rows].flatten(1, 2), [instructions[i] for i in rows.tolist()])
            latents = latents.index_copy(0, rows, self.head(*feats).to(latents.dtype))
        new["latents"] = latents.detach()
        return self.integrate(p, latents), TensorDict(new, batch_size=state.batch_size), refresh

    def _encode(self, image: Tensor, rows: Tensor) -> Tensor:
        """The latents [B, C, h, w] of the frames uint8 [B, 3, H, W] where ``rows`` [B] bool
        (zeros elsewhere: never read)."""
        wm = self.world_model
        if rows.all():  # refresh 1 (the default): every frame, no scatter
            with self._grad():
                return wm.encode(image).float()
        side = wm.latent_size
        z = torch.zeros(image.shape[0], wm.cfg.latent_channels, side, side, device=image.device)
        if rows.any():
            idx = rows.nonzero().squeeze(-1)
            with self._grad():
                z = z.index_copy(0, idx, wm.encode(image[idx]).float())
        return z
