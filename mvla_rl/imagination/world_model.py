"""The world model: recent frames + instruction -> the latent change of K future frames,
by video diffusion.

Stable-Video-Diffusion style, in the latent space of a small KL autoencoder (the UNet
runs on 8x8 latents, not 32x32 pixels). The UNet is diffusers'
``UNetSpatioTemporalConditionModel``, the class real SVD weights load into. The latents
of the current frame and of the ``past_frames`` before it are concatenated on channels
to every noisy future latent (SVD's image conditioning, widened: one frame does not show
which way or how fast things move, two do); the instruction, embedded byte by byte and
averaged, is the cross-attention context. It predicts x0 (the paper adapts the world
model with an x0-reconstruction loss) of the *change* of the latents from the current
frame's, so what the UNet learns is motion.

This file is the model and its training losses; as in diffusers, sampling lives apart:
``pipeline.WorldModelPipeline`` denoises (imagined frames, or the UNet features
imagination reads), and ``features`` holds the head that reads them.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from diffusers import DDPMScheduler
from torch import Tensor, nn

from mvla_rl.compiled import Backend, CompiledCall
from mvla_rl.config import WorldModelConfig
from mvla_rl.encoders.tokenizer import ByteTokenizer
from mvla_rl.imagination.features import UNetFeatures

if TYPE_CHECKING:  # diffusers' model packages import every model they hold (seconds): loaded when built
    from diffusers import AutoencoderKL, UNetSpatioTemporalConditionModel


class TemporalConv(nn.Conv3d):
    """A 3-D convolution over time alone (kernel (k, 1, 1), SVD's temporal ResNet blocks),
    computed as the 2-D convolution it is over [B, C, T, H*W]: the same weights and result
    as ``nn.Conv3d``, without PyTorch's slow reference 3-D kernel, which small CPU shapes
    fall back to."""

    def forward(self, x: Tensor) -> Tensor:
        b, c, t, h, w = x.shape
        y = F.conv2d(
            x.reshape(b, c, t, h * w), self.weight.squeeze(-1), self.bias, padding=(self.padding[0], 0)
        )
        return y.reshape(b, y.shape[1], y.shape[2], h, w)

    @staticmethod
    def applies_to(conv: nn.Module) -> bool:
        return (
            type(conv) is nn.Conv3d
            and tuple(conv.kernel_size[1:]) == (1, 1)
            and tuple(conv.stride) == (1, 1, 1)
            and tuple(conv.dilation) == (1, 1, 1)
            and tuple(conv.padding[1:]) == (0, 0)
            and conv.groups == 1
            and conv.padding_mode == "zeros"
        )


def temporal_convs(module: nn.Module) -> None:
    """Turn ``module``'s time-only 3-D convolutions into ``TemporalConv`` in place (their
    parameters, state-dict keys and outputs unchanged)."""
    for m in module.modules():
        if TemporalConv.applies_to(m):
            m.__class__ = TemporalConv


def _load_svd(root: str, past_frames: int) -> tuple[nn.Module, UNetSpatioTemporalConditionModel]:
    """The autoencoder and UNet of a local Stable Video Diffusion directory (diffusers'
    layout: ``unet/`` and ``vae/``, an ``AutoencoderKLTemporalDecoder`` or ``AutoencoderKL``).
    SVD conditions on one image latent; the ``past_frames`` latents read before it get new
    ``conv_in`` input channels initialised to zero, so the loaded UNet computes exactly what
    it did until adaptation teaches it to use them."""
    from diffusers import AutoencoderKL, AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel

    path = Path(root)
    for part in ("unet", "vae"):
        if not (path / part / "config.json").exists():
            raise FileNotFoundError(f"{path} is not a local SVD checkpoint: no {part}/config.json")
    unet = UNetSpatioTemporalConditionModel.from_pretrained(path / "unet", local_files_only=True)
    kind = json.loads((path / "vae" / "config.json").read_text()).get("_class_name")
    vae_cls = AutoencoderKLTemporalDecoder if kind == "AutoencoderKLTemporalDecoder" else AutoencoderKL
    vae = vae_cls.from_pretrained(path / "vae", local_files_only=True)
    c = vae.config.latent_channels
    if unet.config.in_channels != 2 * c:
        raise ValueError(
            f"{path}: the UNet reads {unet.config.in_channels} channels, SVD's layout is 2 x "
            f"{c} (noisy latents, then the conditioning image's)"
        )
    if past_frames:
        old = unet.conv_in
        new = nn.Conv2d((2 + past_frames) * c, old.out_channels, old.kernel_size, old.stride, old.padding)
        with torch.no_grad():
            new.weight.zero_()
            new.weight[:, :c] = old.weight[:, :c]  # noisy latents
            new.weight[:, -c:] = old.weight[:, c:]  # the current frame, last (past frames: zeros)
            new.bias.copy_(old.bias)
        unet.conv_in = new
        unet.register_to_config(in_channels=new.in_channels)
    return vae, unet


class PosteriorMean(nn.Module):
    """The autoencoder's posterior mean, scaled: images in [-1, 1] [N, 3, H, W] -> latents
    [N, C, h, w]; a module of its own so that inference runs it as a compiled graph."""

    def __init__(self, vae: nn.Module):
        super().__init__()
        self.vae = vae

    def forward(self, x: Tensor) -> Tensor:
        return self.vae.encode(x).latent_dist.mean * self.vae.config.scaling_factor


class LatentVideoWorldModel(nn.Module):
    """``cfg.pretrained``: the UNet and autoencoder of a local SVD checkpoint (their sizes
    replace ``latent_channels``, ``vae_channels``, ``unet_channels`` and ``text_width``);
    otherwise the small configuration of ``cfg``, trained from scratch."""

    def __init__(self, cfg: WorldModelConfig, compiled: Backend = "eager"):
        """``compiled``: how inference runs the UNet for features (``mvla_rl.compiled``)."""
        super().__init__()
        if cfg.image_size is None:
            raise ValueError("WorldModelConfig.image_size is None: set the frames' side in pixels")
        if cfg.pretrained:
            self.vae, self.unet = _load_svd(cfg.pretrained, cfg.past_frames)
            cfg = dataclasses.replace(
                cfg,
                latent_channels=self.vae.config.latent_channels,
                vae_channels=tuple(self.vae.config.block_out_channels),
                unet_channels=tuple(self.unet.config.block_out_channels),
                text_width=self.unet.config.cross_attention_dim,
            )
        else:
            self.vae, self.unet = self._small(cfg)
        temporal_convs(self.unet)
        # SVD's temporal decoder mixes a clip's frames, so it is told how many a clip holds
        self._clip_decoder = "num_frames" in inspect.signature(self.vae.decode).parameters
        self.cfg = cfg
        self.unet_features = CompiledCall(
            UNetFeatures(self.unet), compiled, owner=self.unet, field="execution.compiled"
        )
        self.posterior_mean = CompiledCall(
            PosteriorMean(self.vae), compiled, owner=self.vae, field="execution.compiled"
        )
        self.latent_size = cfg.image_size // 2 ** (len(cfg.vae_channels) - 1)
        self.tokenizer = ByteTokenizer(cfg.max_prompt_bytes, field="max_prompt_bytes")
        self.text = nn.Embedding(self.tokenizer.vocab_size, cfg.text_width)
        schedule = {
            "num_train_timesteps": cfg.train_steps,
            "beta_schedule": "squaredcos_cap_v2",
            "prediction_type": "sample",
        }
        self.schedule = schedule  # the pipeline's DDIM sampler shares it
        self.scheduler = DDPMScheduler(**schedule)  # training's noise
        self.feature_channels = [cfg.unet_channels[-1], *reversed(cfg.unet_channels)]  # mid, then up blocks

    @staticmethod
    def _small(cfg: WorldModelConfig) -> tuple[AutoencoderKL, UNetSpatioTemporalConditionModel]:
        from diffusers import AutoencoderKL, UNetSpatioTemporalConditionModel

        n = len(cfg.vae_channels)
        vae = AutoencoderKL(
            in_channels=3,
            out_channels=3,
            down_block_types=("DownEncoderBlock2D",) * n,
            up_block_types=("UpDecoderBlock2D",) * n,
            block_out_channels=cfg.vae_channels,
            latent_channels=cfg.latent_channels,
            norm_num_groups=8,
            sample_size=cfg.image_size,
        )
        heads = tuple(max(c // 16, 1) for c in cfg.unet_channels)
        unet = UNetSpatioTemporalConditionModel(
            sample_size=cfg.image_size // 2 ** (n - 1),
            in_channels=(2 + cfg.past_frames) * cfg.latent_channels,
            out_channels=cfg.latent_channels,
            down_block_types=("CrossAttnDownBlockSpatioTemporal",)
            + ("DownBlockSpatioTemporal",) * (len(heads) - 1),
            up_block_types=("UpBlockSpatioTemporal",) * (len(heads) - 1)
            + ("CrossAttnUpBlockSpatioTemporal",),
            block_out_channels=cfg.unet_channels,
            layers_per_block=1,
            cross_attention_dim=cfg.text_width,
            transformer_layers_per_block=1,
            num_attention_heads=heads,
            addition_time_embed_dim=16,
            projection_class_embeddings_input_dim=48,
            num_frames=cfg.horizon,
        )
        return vae, unet

    # ---- pieces -------------------------------------------------------------------------
    def encode(self, frames: Tensor) -> Tensor:
        """uint8 [..., 3, H, W] -> latents [..., C, h, w] (the posterior mean, scaled)."""
        lead = frames.shape[:-3]
        x = frames.reshape(-1, *frames.shape[-3:]).float() / 127.5 - 1
        z = self.posterior_mean(x)
        return z.reshape(*lead, *z.shape[1:])

    def _vae_decode(self, z: Tensor, frames: int) -> Tensor:
        """Unscaled latents [N, C, h, w] (clips of ``frames`` in a row) -> images in [-1, 1]-ish."""
        if self._clip_decoder:
            return self.vae.decode(z, num_frames=frames).sample
        return self.vae.decode(z).sample

    def decode(self, latents: Tensor) -> Tensor:
        """latents [..., C, h, w] (``[B, K, ...]``: clips of K frames) -> images float
        [..., 3, H, W] in [0, 1]."""
        lead = latents.shape[:-3]
        flat = latents.reshape(-1, *latents.shape[-3:]) / self.vae.config.scaling_factor
        x = self._vae_decode(flat, lead[-1] if len(lead) > 1 else 1)
        return ((x.clamp(-1, 1) + 1) / 2).reshape(*lead, *x.shape[1:])

    def context(self, instructions: list[str]) -> Tensor:
        ids, _ = self.tokenizer.encode(instructions)
        ids = ids.to(self.text.weight.device)
        keep = (ids != self.tokenizer.pad).float()[..., None]
        return ((self.text(ids) * keep).sum(1) / keep.sum(1)).unsqueeze(1)  # [B, 1, text_width]

    def condition(self, frames: Tensor) -> Tensor:
        """uint8 [B, P+1, 3, H, W] (oldest first, the current frame last) -> the conditioning
        latents stacked on channels [B, (P+1) C, h, w]."""
        n, size = self.cfg.past_frames + 1, self.cfg.image_size
        if frames.ndim != 5 or tuple(frames.shape[1:]) != (n, 3, size, size):
            raise ValueError(
                f"the world model reads the last {n} frames as [B, {n}, 3, {size}, {size}] "
                f"(past_frames={self.cfg.past_frames}), got {tuple(frames.shape)}"
            )
        return self.encode(frames).flatten(1, 2)

    def current_latents(self, zc: Tensor) -> Tensor:
        """The current frame's latents [B, C, h, w] from the stacked conditioning."""
        return zc[:, -self.cfg.latent_channels :]

    def predict(
        self, noisy: Tensor, tau: Tensor, zc: Tensor, context: Tensor, features: bool = False
    ) -> Tensor | tuple[Tensor, ...]:
        """The UNet's predicted latent change of the future [B, K, C, h, w] from noisy ones at
        timesteps ``tau`` [B], conditioning latents zc (see ``condition``) and the instruction
        ``context``; with ``features``, also its mid and up blocks' outputs (through the
        compiled call in inference: ``UNetFeatures``)."""
        cond = zc[:, None].expand(-1, noisy.shape[1], -1, -1, -1)
        ids = torch.zeros(noisy.shape[0], 3, device=noisy.device)
        x = torch.cat([noisy, cond], 2)
        if features:
            return self.unet_features(x, tau, context, ids)
        return self.unet(x, tau, context, ids).sample

    # ---- training -------------------------------------------------------------------------
    def vae_loss(self, frames: Tensor) -> Tensor:
        """Autoencoder reconstruction (+ a small KL) on uint8 frames [..., 3, H, W]."""
        x = frames.reshape(-1, *frames.shape[-3:]).float() / 127.5 - 1
        post = self.vae.encode(x).latent_dist
        recon = self._vae_decode(post.sample(), frames.shape[-4] if frames.ndim > 4 else 1)
        return F.mse_loss(recon, x) + 1e-6 * post.kl().mean()

    def loss(self, frames: Tensor, future: Tensor, instructions: list[str]) -> Tensor:
        """x0-reconstruction loss: frames uint8 [B, P+1, 3, H, W] (see ``condition``), future
        uint8 [B, K, 3, H, W]."""
        with torch.no_grad():
            zc, zf = self.condition(frames), self.encode(future)
        return self.latent_loss(zc, zf, instructions)

    def latent_loss(self, zc: Tensor, future: Tensor, instructions: list[str]) -> Tensor:
        """``loss`` on latents already encoded (the autoencoder frozen): zc [B, (P+1) C, h, w]
        (see ``condition``), future [B, K, C, h, w]."""
        z0 = future - self.current_latents(zc)[:, None]
        noise = torch.randn_like(z0)
        tau = torch.randint(0, self.cfg.train_steps, (z0.shape[0],), device=z0.device)
        noisy = self.scheduler.add_noise(z0, noise, tau)
        return F.mse_loss(self.predict(noisy, tau, zc, self.context(instructions)), z0)
