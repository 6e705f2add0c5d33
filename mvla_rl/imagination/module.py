"""Imagination as TorchRL recurrent state (MemoryVLA++).

Per call: (every ``refresh`` calls, or on ``is_init``) the frozen world model partially
denoises from seeded noise, its multi-scale features go through the FPN and the
imagination former to ``z_img [K, N_q, d_p]``, which is carried under ``"imagination"``
(read at the root, written to ``("next", "imagination")``, declared by the policy's
primer). The world model also reads the ``past_frames`` frames before the current one:
they are carried in the same state (``("imagination", "past")``, uint8, filled with the
current frame on ``is_init`` as ``CatFrames`` pads) and shift every call, refresh or not.
Memory-guided integration then turns the memory-augmented perceptual tokens p~ into
p_bar. The cognitive token passes on unchanged.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn
from torchrl.data import Composite, Unbounded

from mvla_rl.config import ImaginationConfig
from mvla_rl.imagination.former import ImaginationFormer
from mvla_rl.imagination.integration import MemoryGuidedIntegration
from mvla_rl.imagination.world_model import FeaturePyramid, LatentVideoWorldModel, WorldModelConfig


class LatentImagination(nn.Module):
    def __init__(self, cfg: ImaginationConfig, image_size: int, width: int):
        super().__init__()
        self.cfg = cfg
        self.world_model = LatentVideoWorldModel(
            WorldModelConfig(
                horizon=cfg.horizon,
                image_size=image_size,
                latent_channels=cfg.latent_channels,
                vae_channels=cfg.vae_channels,
                unet_channels=cfg.unet_channels,
                text_width=cfg.text_width,
                past_frames=cfg.past_frames,
                pretrained=cfg.world_model_path,
            )
        )
        self.world_model.requires_grad_(cfg.trainable_world_model)
        self.fpn = FeaturePyramid(self.world_model.feature_channels, width, cfg.tokens)
        self.former = ImaginationFormer(cfg.horizon, cfg.queries, width, cfg.heads)
        self.integration = MemoryGuidedIntegration(width, cfg.heads, cfg.integration)
        self.state_keys = [("imagination", "latents"), ("imagination", "age"), ("imagination", "valid")]
        spec = {
            "latents": Unbounded((cfg.horizon, cfg.queries, width)),
            "age": Unbounded((1,), dtype=torch.int64),
            "valid": Unbounded((1,), dtype=torch.bool),
        }
        if cfg.past_frames > 0:
            self.state_keys.append(("imagination", "past"))
            spec["past"] = Unbounded((cfg.past_frames, 3, image_size, image_size), dtype=torch.uint8)
        self._spec = Composite(imagination=Composite(spec))

    def primer(self) -> Composite:
        return self._spec.clone()

    def empty(self, batch: tuple[int, ...], device: torch.device | str = "cpu") -> TensorDict:
        return self._spec["imagination"].zero().expand(*batch).clone().to(device)

    def features(self, frames: Tensor, instructions: list[str]) -> list[Tensor]:
        """The world model's multi-scale features of the last frames (uint8 [B, P+1, 3, H, W],
        the current one last), from the seeded noise sample: fixed per frame while the
        world model is frozen."""
        generator = torch.Generator(device=frames.device).manual_seed(self.cfg.noise_seed)
        with torch.set_grad_enabled(self.cfg.trainable_world_model and torch.is_grad_enabled()):
            return self.world_model.features(frames, instructions, self.cfg.denoise_steps, generator)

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
        age = state["age"].squeeze(-1)
        refresh = is_init | ~state["valid"].squeeze(-1) | (age >= self.cfg.refresh)
        latents = state["latents"]
        frames = image[:, None]
        if self.cfg.past_frames > 0:
            past = state["past"]
            if past.dtype != torch.uint8 or past.shape[1:] != (self.cfg.past_frames, *image.shape[1:]):
                raise ValueError(
                    f"imagination state 'past' must be uint8 {(self.cfg.past_frames, *image.shape[1:])} "
                    f"per env, got {past.dtype} {tuple(past.shape[1:])}"
                )
            fill = image[:, None].expand_as(past)
            past = torch.where(is_init.view(-1, 1, 1, 1, 1), fill, past)
            frames = torch.cat([past, frames], 1)
        if refresh.any():
            rows = refresh.nonzero().squeeze(-1)
            fresh = self.imagine(frames[rows], [instructions[i] for i in rows.tolist()])
            latents = latents.index_copy(0, rows, fresh.to(latents.dtype))
        new_age = torch.where(refresh, torch.ones_like(age), age + 1)
        new = {"latents": latents.detach(), "age": new_age[:, None], "valid": torch.ones_like(state["valid"])}
        if self.cfg.past_frames > 0:
            new["past"] = frames[:, 1:].contiguous()
        return self.integration(p, latents), TensorDict(new, batch_size=state.batch_size), refresh
