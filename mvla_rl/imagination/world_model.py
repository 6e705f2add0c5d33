"""The world model: recent frames + instruction -> K future frames, by video diffusion.

Stable-Video-Diffusion style, in the latent space of a small KL autoencoder (measured
on this CPU: the same 1.3M-parameter spatio-temporal UNet takes ~22 ms per forward on
8x8x4 latents vs ~146 ms on 32x32 pixels, 8 frames, batch 1). The UNet is diffusers'
``UNetSpatioTemporalConditionModel``, the class real SVD weights load into. The latents
of the current frame and of the ``past_frames`` before it are concatenated on channels
to every noisy future latent (SVD's image conditioning, widened: one frame does not show
which way or how fast things move, two do);
the instruction, embedded byte by byte and averaged, is the cross-attention context.
It predicts x0 (the paper adapts the world model with an x0-reconstruction loss) of the
*change* of the latents from the current frame's, so what the UNet learns is motion. An
imagined frame composites the current frame with the decoded future: each pixel is the
decoded future's where the decoded change there, |decode(z + dz) - decode(z)|, reaches
``change_threshold``, the current frame's where it is nil, and blended in between (the
previous frame composited with generated pixels through a change mask, as in Finn et
al.'s CDNA video prediction, here with the mask read from the decoded change). Predicting
no change reproduces the current frame exactly, and the autoencoder's blur stays out of
the static scene. Decoding the future latents directly lost 0.3 dB PSNR to the
copy-the-frame baseline on the moving-object tasks, mostly in the static scene; adding
the decoded change to the current frame, ``current + decode(z + dz) - decode(z)``, left a
colour-inverted ghost of the autoencoder's blur where things moved.

``features()`` runs partial denoising (1, 3 or 5 steps from seeded noise) and returns
the multi-scale intermediate UNet features (mid block and every up block, read with
forward hooks) of the last step: the input of the imagination FPN.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor, nn

from mvla_rl.compiled import Backend, CompiledCall
from mvla_rl.encoders.tokenizer import ByteTokenizer
from mvla_rl.schema import check_types

if TYPE_CHECKING:  # diffusers' model packages import every model they hold (seconds): loaded when built
    from diffusers import AutoencoderKL, UNetSpatioTemporalConditionModel


@dataclass
class WorldModelConfig:
    horizon: int = 4  # K imagined frames
    image_size: int = 64
    latent_channels: int = 4
    vae_channels: tuple[int, ...] = (16, 32, 32, 32)  # three downsamplings: 64 -> 8
    unet_channels: tuple[int, ...] = (32, 64)
    text_width: int = 64
    max_prompt_bytes: int = 96
    train_steps: int = 100
    past_frames: int = 1  # frames before the current one in the conditioning (0: the current alone)
    change_threshold: float = 0.2  # decoded change (0-1 colour) from which a pixel is the decoded future
    pretrained: str | None = None  # a local SVD directory (unet/, vae/): its weights and sizes

    def __post_init__(self):
        check_types(self)
        if self.change_threshold <= 0:
            raise ValueError(f"change_threshold must be > 0, got {self.change_threshold}")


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


class LatentVideoWorldModel(nn.Module):
    """``cfg.pretrained``: the UNet and autoencoder of a local SVD checkpoint (their sizes
    replace ``latent_channels``, ``vae_channels``, ``unet_channels`` and ``text_width``);
    otherwise the small configuration of ``cfg``, trained from scratch."""

    def __init__(self, cfg: WorldModelConfig, compiled: Backend = "eager"):
        """``compiled``: how inference runs the UNet for features (``mvla_rl.compiled``)."""
        super().__init__()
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
        # SVD's temporal decoder mixes a clip's frames, so it is told how many a clip holds
        self._clip_decoder = "num_frames" in inspect.signature(self.vae.decode).parameters
        self.cfg = cfg
        self.unet_features = CompiledCall(
            UNetFeatures(self.unet), compiled, owner=self.unet, field="execution.compiled"
        )
        self.latent_size = cfg.image_size // 2 ** (len(cfg.vae_channels) - 1)
        self.tokenizer = ByteTokenizer(cfg.max_prompt_bytes, field="max_prompt_bytes")
        self.text = nn.Embedding(self.tokenizer.vocab_size, cfg.text_width)
        schedule = {
            "num_train_timesteps": cfg.train_steps,
            "beta_schedule": "squaredcos_cap_v2",
            "prediction_type": "sample",
        }
        self.scheduler = DDPMScheduler(**schedule)
        self.sampler = DDIMScheduler(**schedule, clip_sample=False)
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
        z = self.vae.encode(x).latent_dist.mean * self.vae.config.scaling_factor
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

    def _current(self, zc: Tensor) -> Tensor:
        """The current frame's latents [B, C, h, w] from the stacked conditioning."""
        return zc[:, -self.cfg.latent_channels :]

    def _unet(
        self, noisy: Tensor, tau: Tensor, zc: Tensor, context: Tensor, features: bool = False
    ) -> Tensor | tuple[Tensor, ...]:
        """The UNet's predicted latents; with ``features``, also its mid and up blocks'
        outputs (``latent_features``), through the compiled call in inference."""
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
        z0 = future - self._current(zc)[:, None]
        noise = torch.randn_like(z0)
        tau = torch.randint(0, self.cfg.train_steps, (z0.shape[0],), device=z0.device)
        noisy = self.scheduler.add_noise(z0, noise, tau)
        return F.mse_loss(self._unet(noisy, tau, zc, self.context(instructions)), z0)

    # ---- imagination ----------------------------------------------------------------------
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
        ctx = self.context(instructions)
        b = zc.shape[0]
        shape = (1 if shared_noise else b, self.cfg.horizon, self.cfg.latent_channels, *zc.shape[-2:])
        x = torch.randn(shape, generator=generator, device=zc.device).expand(b, *shape[1:])
        self.sampler.set_timesteps(steps)
        x0, blocks = x, ()
        for tau in self.sampler.timesteps:
            out = self._unet(x, torch.full((b,), int(tau), device=x.device), zc, ctx, features)
            x0, blocks = (out[0], out[1:]) if features else (out, ())
            x = self.sampler.step(x0, tau, x, eta=0.0).prev_sample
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
        zc = self.condition(frames)
        return self.apply_change(frames, zc, self._denoise(zc, instructions, steps, generator))

    def apply_change(self, frames: Tensor, zc: Tensor, change: Tensor) -> Tensor:
        """The current frame where a latent change [B, K, C, h, w] decodes to nothing, the
        decoded future where it decodes to at least ``change_threshold`` (in any colour
        channel), linearly blended in between: float [B, K, 3, H, W] in [0, 1] (frames uint8
        [B, P+1, 3, H, W], zc their ``condition``)."""
        z = self._current(zc)[:, None]
        future, still = self.decode(z + change), self.decode(z)
        mask = ((future - still).abs().amax(-3, keepdim=True) / self.cfg.change_threshold).clamp(max=1)
        current = frames[:, -1:].float() / 255
        return current + mask * (future - current)

    @torch.no_grad()
    def reconstruct_future(self, frames: Tensor, future: Tensor) -> Tensor:
        """What a perfect UNet would imagine: ``imagine``'s output from the true future's
        latents (future uint8 [B, K, 3, H, W]); the autoencoder's limit on the prediction."""
        zc = self.condition(frames)
        return self.apply_change(frames, zc, self.encode(future) - self._current(zc)[:, None])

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
        return self.latent_features(self.condition(frames), instructions, steps, generator)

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
        b, k = zc.shape[0], self.cfg.horizon
        return [f.reshape(b, k, *f.shape[1:]) for f in last]


class UNetFeatures(nn.Module):
    """The UNet's predicted latents and its mid and up blocks' outputs (what imagination
    reads), as one function of tensors: forward hooks are Python, so a traced graph would
    not run them, but it returns what they capture while tracing."""

    def __init__(self, unet: nn.Module):
        super().__init__()
        self.unet = unet

    def forward(self, x: Tensor, tau: Tensor, context: Tensor, ids: Tensor) -> tuple[Tensor, ...]:
        captured: list[Tensor] = []

        def grab(module, args, out):
            captured.append(out if torch.is_tensor(out) else out[0])

        hooks = [blk.register_forward_hook(grab) for blk in (self.unet.mid_block, *self.unet.up_blocks)]
        try:
            sample = self.unet(x, tau, context, ids, return_dict=False)[0]
        finally:
            for h in hooks:
                h.remove()
        return (sample, *captured)


class FeaturePyramid(nn.Module):
    """FPN over coarse-to-fine features [B, K, C_s, H_s, W_s] -> tokens [B, K, N_z, d].

    1x1 lateral convs to ``width``, top-down (upsample the coarser map and add), then the
    finest map is average-pooled to a sqrt(N_z) x sqrt(N_z) grid of tokens.
    """

    def __init__(self, in_channels: list[int], width: int, tokens: int):
        super().__init__()
        side = int(tokens**0.5)
        if side * side != tokens:
            raise ValueError(f"tokens={tokens} must be a square number")
        self.side = side
        self.lateral = nn.ModuleList(nn.Conv2d(c, width, 1) for c in in_channels)
        self.smooth = nn.Conv2d(width, width, 3, padding=1)
        self.norm = nn.LayerNorm(width)

    def forward(self, features: list[Tensor]) -> Tensor:
        b, k = features[0].shape[:2]
        x = None
        for lateral, f in zip(self.lateral, features, strict=True):
            y = lateral(f.flatten(0, 1))
            x = y if x is None else y + F.interpolate(x, size=y.shape[-2:], mode="nearest")
        x = F.adaptive_avg_pool2d(self.smooth(x), self.side)
        return self.norm(x.flatten(2).transpose(1, 2)).reshape(b, k, self.side * self.side, -1)
