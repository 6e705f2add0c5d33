"""Imagination as TorchRL recurrent state (MemoryVLA++).

Per call: (every ``refresh`` calls, or on ``is_init``) the frozen world model partially
denoises from seeded noise, its multi-scale features go through the FPN and the
imagination former to ``z_img [K, N_q, d_p]``, which is carried under ``"imagination"``
(read at the root, written to ``("next", "imagination")``, declared by the policy's
primer). Memory-guided integration then turns the memory-augmented perceptual tokens
p~ into p_bar. The cognitive token passes on unchanged.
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
            )
        )
        self.world_model.requires_grad_(cfg.trainable_world_model)
        self.fpn = FeaturePyramid(self.world_model.feature_channels, width, cfg.tokens)
        self.former = ImaginationFormer(cfg.horizon, cfg.queries, width, cfg.heads)
        self.integration = MemoryGuidedIntegration(width, cfg.heads, cfg.integration)
        self.state_keys = [("imagination", "latents"), ("imagination", "age"), ("imagination", "valid")]
        self._spec = Composite(
            imagination=Composite(
                latents=Unbounded((cfg.horizon, cfg.queries, width)),
                age=Unbounded((1,), dtype=torch.int64),
                valid=Unbounded((1,), dtype=torch.bool),
            )
        )

    def primer(self) -> Composite:
        return self._spec.clone()

    def empty(self, batch: tuple[int, ...], device: torch.device | str = "cpu") -> TensorDict:
        return self._spec["imagination"].zero().expand(*batch).clone().to(device)

    def features(self, image: Tensor, instructions: list[str]) -> list[Tensor]:
        """The world model's multi-scale features of the current frames (uint8 [B, 3, H, W]),
        from the seeded noise sample: fixed per frame while the world model is frozen."""
        generator = torch.Generator(device=image.device).manual_seed(self.cfg.noise_seed)
        with torch.set_grad_enabled(self.cfg.trainable_world_model and torch.is_grad_enabled()):
            return self.world_model.features(image, instructions, self.cfg.denoise_steps, generator)

    def imagine(self, image: Tensor, instructions: list[str], features: list[Tensor] | None = None) -> Tensor:
        """z_img [B, K, N_q, d] from the current frame and instructions, or from their
        precomputed ``features`` (see ``imagination.cache``)."""
        return self.former(self.fpn(features if features is not None else self.features(image, instructions)))

    def step(
        self, p: Tensor, image: Tensor, instructions: list[str], state: TensorDictBase, is_init: Tensor
    ) -> tuple[Tensor, TensorDict, Tensor]:
        """Flat batch: (p_bar [B, N, d], new state [B], refreshed [B] bool)."""
        age = state["age"].squeeze(-1)
        refresh = is_init | ~state["valid"].squeeze(-1) | (age >= self.cfg.refresh)
        latents = state["latents"]
        if refresh.any():
            rows = refresh.nonzero().squeeze(-1)
            fresh = self.imagine(image[rows], [instructions[i] for i in rows.tolist()])
            latents = latents.index_copy(0, rows, fresh.to(latents.dtype))
        new_age = torch.where(refresh, torch.ones_like(age), age + 1)
        new_state = TensorDict(
            {"latents": latents.detach(), "age": new_age[:, None], "valid": torch.ones_like(state["valid"])},
            batch_size=state.batch_size,
        )
        return self.integration(p, latents), new_state, refresh
