"""Diffusion training and DDIM sampling of action chunks, with classifier-free guidance.

The model (``DiT``) and the samplers (diffusers' ``DDPMScheduler`` for training noise,
``DDIMScheduler`` for inference) are separate objects, as in diffusers.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor, nn

from mvla_rl.action.compiled import CompiledDenoiser
from mvla_rl.action.dit import DiT, KeysValues
from mvla_rl.compiled import Backend
from mvla_rl.config import ActionConfig


class DiffusionActionExpert(nn.Module):
    """Diffusion over normalised chunks [B, T, A] in [-1, 1]; the DiT predicts the noise
    (``prediction="epsilon"``, the paper) or the clean chunk (``"sample"``)."""

    def __init__(
        self,
        cfg: ActionConfig,
        cognitive_width: int,
        perceptual_width: int,
        compiled: Backend = "eager",
        grid: int | None = None,
    ):
        """``compiled``: how inference runs the denoising step (``mvla_rl.compiled``);
        ``grid``: the encoder's patch-grid side (read with ``cfg.perceptual_position``)."""
        super().__init__()
        if cfg.prediction not in ("epsilon", "sample"):
            raise ValueError(f"unknown prediction {cfg.prediction!r}: use 'epsilon' or 'sample'")
        self.cfg = cfg
        self.model = DiT(
            cfg.action_dim,
            cfg.chunk,
            cfg.width,
            cfg.depth,
            cfg.heads,
            cognitive_width,
            perceptual_width,
            cfg.conditioning,
            grid if cfg.perceptual_position else None,
        )
        self.denoise = CompiledDenoiser(self.model, compiled)  # model.denoise, compiled in inference
        self.null_cognitive = nn.Parameter(torch.randn(cognitive_width) * 0.02)  # CFG's unconditional token
        schedule = {
            "num_train_timesteps": cfg.train_steps,
            "beta_schedule": "squaredcos_cap_v2",
            "prediction_type": cfg.prediction,
            "clip_sample": False,
        }
        self.train_scheduler = DDPMScheduler(**schedule)
        self.sampler = DDIMScheduler(**schedule)
        self.sampler.set_timesteps(cfg.inference_steps)

    def loss(
        self,
        perceptual: Tensor,
        cognitive: Tensor,
        actions: Tensor,
        pad: Tensor | None = None,
        noise: Tensor | None = None,
        tau: Tensor | None = None,
        weight: Tensor | None = None,
    ) -> Tensor:
        """Masked MSE on the clean chunk (``prediction="sample"``) or the noise; each sample
        repeated ``repeat`` times with fresh noise and timesteps; the cognitive token is
        dropped to the null token w.p. ``cfg_dropout``.

        ``noise [B, repeat, T, A]`` and ``tau [B, repeat]`` fix the draws (a reproducible
        validation loss, or data-parallel runs compared with one process). ``weight [B]``:
        per-sample weights, the loss their weighted mean over unpadded steps."""
        r = self.cfg.repeat
        # row b's r draws at rows b r .. b r + r - 1, all reading perceptual[b] (see DiT)
        c, a = cognitive.repeat_interleave(r, 0), actions.repeat_interleave(r, 0)
        drop = torch.rand(c.shape[0], 1, device=c.device) < self.cfg.cfg_dropout
        c = torch.where(drop, self.null_cognitive.expand_as(c), c)
        noise = torch.randn_like(a) if noise is None else noise.reshape(a.shape)
        tau = (
            torch.randint(0, self.cfg.train_steps, (a.shape[0],), device=a.device)
            if tau is None
            else tau.reshape(-1)
        )
        out = self.model(self.train_scheduler.add_noise(a, noise, tau), tau, c, perceptual)
        target = noise if self.cfg.prediction == "epsilon" else a
        err = F.mse_loss(out, target, reduction="none").mean(-1)
        keep = torch.ones_like(err) if pad is None else (~pad.repeat_interleave(r, 0)).float()
        if weight is not None:
            keep = keep * weight.to(err.dtype).repeat_interleave(r, 0)[:, None]
        return (err * keep).sum() / keep.sum().clamp(min=1e-8)

    def predict(self, noisy: Tensor, tau: Tensor, kv: KeysValues, cognitive: Tensor, scale: float) -> Tensor:
        """Guided prediction (noise or clean chunk): ``u + scale (c - u)`` in one doubled
        batch (each row's pair consecutive, reading its perceptual row once); no doubling
        at scale <= 1. ``kv``: ``model.perceptual_kv(perceptual)``, the same for every step
        of a chain."""
        if scale <= 1.0:
            return self.denoise(noisy, tau, cognitive, kv)
        null = self.null_cognitive.expand_as(cognitive)
        pairs = torch.stack([cognitive, null], 1).flatten(0, 1)  # row b's pair at rows 2b, 2b + 1
        eps = self.denoise(noisy.repeat_interleave(2, 0), tau.repeat_interleave(2), pairs, kv)
        cond, uncond = eps.view(-1, 2, *eps.shape[1:]).unbind(1)
        return uncond + scale * (cond - uncond)

    @torch.no_grad()
    def sample(
        self,
        perceptual: Tensor,
        cognitive: Tensor,
        generator: torch.Generator | None = None,
        scale: float | None = None,
        steps: int | None = None,
    ) -> Tensor:
        """DDIM (eta 0) from Gaussian noise -> chunk [B, T, A] in normalised units; the
        perceptual keys and values are projected once for all the steps."""
        scale = self.cfg.cfg_scale if scale is None else scale
        b = perceptual.shape[0]
        x = torch.randn(
            (b, self.cfg.chunk, self.cfg.action_dim), generator=generator, device=perceptual.device
        )
        steps = steps or self.cfg.inference_steps
        if self.sampler.num_inference_steps != steps:
            self.sampler.set_timesteps(steps)
        kv = self.model.perceptual_kv(perceptual)
        for tau in self.sampler.timesteps:  # DDIM's step reads only the schedule: safe to share
            t = torch.full((b,), int(tau), device=perceptual.device, dtype=torch.long)
            out = self.predict(x, t, kv, cognitive, scale)
            x = self.sampler.step(out, tau, x, eta=0.0).prev_sample
        return x.clamp(-1.0, 1.0)
