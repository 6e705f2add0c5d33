"""Sampling from the world model, as a diffusers pipeline: the model
(``LatentVideoWorldModel``) and the DDIM scheduler are separate objects, and this
denoises with them.

``imagine`` gives future frames: the current frame composited with the decoded future,
each pixel the decoded future's where the decoded change there, |decode(z + dz) -
decode(z)|, reaches ``change_threshold``, the current frame's where it is nil, and
blended in between (the previous frame composited with generated pixels through a change
mask, as in Finn et al.'s CDNA video prediction, here with the mask read from the decoded
change). Predicting no change reproduces the current frame exactly, and the autoencoder's
blur stays out of the static scene (docs/findings.md: why not decode the future directly).

``features`` runs partial denoising (1, 3 or 5 steps from seeded noise) and returns the
multi-scale intermediate UNet features (mid block and every up block) of the last step:
the input of the imagination FPN.
"""

from __future__ import annotations

import torch
from diffusers import DDIMScheduler
from torch import Tensor

from mvla_rl.imagination.world_model import LatentVideoWorldModel


class WorldModelPipeline:
    """Denoising with a ``LatentVideoWorldModel`` and a DDIM scheduler (eta 0) of its
    training schedule. Holds no weights: it follows the model it was given (device,
    train/eval, loaded weights)."""

    def __init__(self, model: LatentVideoWorldModel):
        self.model = model
        self.scheduler = DDIMScheduler(**model.schedule, clip_sample=False)

    def _denoise(
        self,
        zc: Tensor,
        instructions: list[str],
        steps: int,
        generator: torch.Generator | None,
        shared_noise: bool = False,
    ) -> Tensor:
        """The predicted latent change of the K future frames [B, K, C, h, w] from the
        conditioning latents zc (see ``condition``). ``shared_noise``: one noise sample for
        every row, so that a frame's result does not depend on the batch it is in (what
        makes imagination features cacheable)."""
        return self._denoise_chain(zc, instructions, steps, generator, shared_noise)[0]

    def _denoise_chain(
        self,
        zc: Tensor,
        instructions: list[str],
        steps: int,
        generator: torch.Generator | None,
        shared_noise: bool,
        features: bool = False,
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        """``_denoise``'s latents and, with ``features``, the last step's block outputs."""
        ctx = self.model.context(instructions)
        b = zc.shape[0]
        cfg = self.model.cfg
        shape = (1 if shared_noise else b, cfg.horizon, cfg.latent_channels, *zc.shape[-2:])
        x = torch.randn(shape, generator=generator, device=zc.device).expand(b, *shape[1:])
        self.scheduler.set_timesteps(steps)
        x0, blocks = x, ()
        for tau in self.scheduler.timesteps:
            out = self.model.predict(x, torch.full((b,), int(tau), device=x.device), zc, ctx, features)
            x0, blocks = (out[0], out[1:]) if features else (out, ())
            x = self.scheduler.step(x0, tau, x, eta=0.0).prev_sample
        return x0, blocks

    @torch.no_grad()
    def imagine(
        self,
        frames: Tensor,
        instructions: list[str],
        steps: int = 10,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Imagined future frames float [B, K, 3, H, W] in [0, 1] after ``steps`` denoising
        steps, from the last frames uint8 [B, P+1, 3, H, W]: the current frame composited
        with the decoded future (see ``apply_change``)."""
        zc = self.model.condition(frames)
        return self.apply_change(frames, zc, self._denoise(zc, instructions, steps, generator))

    def apply_change(self, frames: Tensor, zc: Tensor, change: Tensor) -> Tensor:
        """The current frame where a latent change [B, K, C, h, w] decodes to nothing, the
        decoded future where it decodes to at least ``change_threshold`` (in any colour
        channel), linearly blended in between: float [B, K, 3, H, W] in [0, 1] (frames uint8
        [B, P+1, 3, H, W], zc their ``condition``)."""
        z = self.model.current_latents(zc)[:, None]
        future, still = self.model.decode(z + change), self.model.decode(z)
        mask = ((future - still).abs().amax(-3, keepdim=True) / self.model.cfg.change_threshold).clamp(max=1)
        current = frames[:, -1:].float() / 255
        return current + mask * (future - current)

    @torch.no_grad()
    def reconstruct_future(self, frames: Tensor, future: Tensor) -> Tensor:
        """What a perfect UNet would imagine: ``imagine``'s output from the true future's
        latents (future uint8 [B, K, 3, H, W]); the autoencoder's limit on the prediction."""
        zc = self.model.condition(frames)
        change = self.model.encode(future) - self.model.current_latents(zc)[:, None]
        return self.apply_change(frames, zc, change)

    def features(
        self,
        frames: Tensor,
        instructions: list[str],
        steps: int = 1,
        generator: torch.Generator | None = None,
    ) -> list[Tensor]:
        """Multi-scale UNet features of the last of ``steps`` denoising steps, coarse to fine,
        each [B, K, C_s, H_s, W_s], from the last frames uint8 [B, P+1, 3, H, W]. The noise
        sample is shared by the rows (see ``_denoise``)."""
        return self.latent_features(self.model.condition(frames), instructions, steps, generator)

    def latent_features(
        self,
        zc: Tensor,
        instructions: list[str],
        steps: int = 1,
        generator: torch.Generator | None = None,
    ) -> list[Tensor]:
        """``features`` from conditioning latents already encoded (zc [B, (P+1) C, h, w],
        see ``condition``): a policy carries its past frames' latents, so that each frame
        is encoded once, not P+1 times."""
        _, last = self._denoise_chain(zc, instructions, steps, generator, shared_noise=True, features=True)
        b, k = zc.shape[0], self.model.cfg.horizon
        return [f.reshape(b, k, *f.shape[1:]) for f in last]
