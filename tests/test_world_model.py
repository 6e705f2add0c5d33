"""The latent video world model (SVD UNet class), its pipeline (imagined frames, partial-denoising
features) and the FPN."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from diffusers import AutoencoderKLTemporalDecoder, UNetSpatioTemporalConditionModel

from mvla_rl.imagination import FeaturePyramid, LatentVideoWorldModel, WorldModelConfig, WorldModelPipeline


def test_the_policy_imports_without_diffusers_models_until_a_world_model_is_built():
    """diffusers' model packages import every model they hold (about 4 s a process here)."""
    code = (
        "import sys, mvla_rl;"
        "from mvla_rl.config import WorldModelConfig;"
        "from mvla_rl.imagination.world_model import LatentVideoWorldModel;"
        "print('diffusers.models.autoencoders' in sys.modules);"
        "LatentVideoWorldModel(WorldModelConfig(horizon=2, image_size=16, vae_channels=(8, 8)));"
        "print('diffusers.models.autoencoders' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True"]


def _model() -> LatentVideoWorldModel:
    torch.manual_seed(0)
    return LatentVideoWorldModel(WorldModelConfig(horizon=3, image_size=32, vae_channels=(8, 16, 16)))


P1 = WorldModelConfig().past_frames + 1  # the frames the default world model reads, the current last


def _frames(b: int, k: int | None = None, seed: int = 0) -> torch.Tensor:
    shape = (b, 3, 32, 32) if k is None else (b, k, 3, 32, 32)
    return torch.randint(0, 256, shape, dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def test_losses_train_and_imagination_has_the_right_shape():
    wm = _model()
    pipe = WorldModelPipeline(wm)
    current, future = _frames(2, P1), _frames(2, 3, seed=1)  # [past..., current], then 3 future frames
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)
    first = None
    for _ in range(15):
        loss = wm.vae_loss(future) + wm.loss(current, future, ["move", "push"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = loss.item() if first is None else first
    assert loss.item() < first
    frames = pipe.imagine(current, ["move", "push"], steps=2, generator=torch.Generator().manual_seed(0))
    assert frames.shape == (2, 3, 3, 32, 32) and 0 <= frames.min() and frames.max() <= 1


def test_imagination_composites_the_current_frame_with_the_decoded_future():
    wm = _model().eval()
    pipe = WorldModelPipeline(wm)
    frames = _frames(2, P1)
    with torch.no_grad():
        torch.nn.init.zeros_(wm.unet.conv_out.weight)
        torch.nn.init.zeros_(wm.unet.conv_out.bias)
        still = pipe.imagine(frames, ["a", "b"], steps=1)  # predicts no change: the current frame, exactly
        current = frames[:, -1].float() / 255
        torch.testing.assert_close(still, current[:, None].expand_as(still))
        torch.nn.init.constant_(wm.unet.conv_out.bias, 0.5)
        z = wm.encode(frames[:, -1])[:, None]
        change = torch.full((2, 3, *z.shape[2:]), 0.5)
        future, decoded_now = wm.decode(z + change), wm.decode(z)
        mask = ((future - decoded_now).abs().amax(2, keepdim=True) / 0.2).clamp(max=1)
        expected = current[:, None] + mask * (future - current[:, None])
        assert 0 < mask.mean() and (mask < 1).any() and (mask == 1).any()  # blended and switched pixels
        torch.testing.assert_close(pipe.imagine(frames, ["a", "b"], steps=1), expected)
    with pytest.raises(ValueError, match="change_threshold must be > 0"):
        WorldModelConfig(change_threshold=0.0)


def test_the_autoencoder_limit_is_the_true_future_decoded_as_a_change():
    wm = _model().eval()
    pipe = WorldModelPipeline(wm)
    frames, future = _frames(2, P1), _frames(2, 3, seed=1)
    current = frames[:, -1].float() / 255
    with torch.no_grad():
        still = pipe.reconstruct_future(frames, frames[:, -1:].expand(-1, 3, -1, -1, -1))
        torch.testing.assert_close(still, current[:, None].expand_as(still))  # no change: the frame itself
        zc = wm.condition(frames)
        change = wm.encode(future) - wm.encode(frames[:, -1])[:, None]
        limit = pipe.reconstruct_future(frames, future)
        torch.testing.assert_close(limit, pipe.apply_change(frames, zc, change))
        assert not torch.allclose(limit, still)
        torch.manual_seed(3)
        online = wm.loss(frames, future, ["a", "b"])
        torch.manual_seed(3)
        encoded = wm.latent_loss(wm.condition(frames), wm.encode(future), ["a", "b"])
    assert online.item() == encoded.item() > 0  # stage 2's loss on stored latents is the same loss


def test_features_are_multiscale_and_fixed_by_the_noise_seed():
    wm = _model().eval()
    pipe = WorldModelPipeline(wm)
    current = _frames(2, P1)
    moved = current.clone()
    moved[:, 0] = _frames(2, seed=9)  # the same current frame after another earlier one
    with torch.no_grad():
        a = pipe.features(current, ["a", "b"], steps=1, generator=torch.Generator().manual_seed(5))
        b = pipe.features(current, ["a", "b"], steps=1, generator=torch.Generator().manual_seed(5))
        c = pipe.features(current, ["a", "b"], steps=3, generator=torch.Generator().manual_seed(5))
        m = pipe.features(moved, ["a", "b"], steps=1, generator=torch.Generator().manual_seed(5))
        with pytest.raises(ValueError, match=rf"last {P1} frames as \[B, {P1}, 3, 32, 32\]"):
            pipe.features(current[:, 1], ["a", "b"])
    assert [f.shape[2] for f in a] == wm.feature_channels
    assert wm.latent_size == 8 and [f.shape[-1] for f in a] == [4, 8, 8]  # mid block, then up blocks
    assert all(f.shape[:2] == (2, 3) for f in a)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y)  # frozen model + seeded noise: cacheable
    assert not torch.allclose(a[-1], c[-1])  # more denoising steps, other features
    assert not torch.allclose(a[-1], m[-1])  # the previous frame (the motion) is read


def test_fpn_tokens_mix_every_scale():
    torch.manual_seed(0)
    fpn = FeaturePyramid([64, 64, 32], width=16, tokens=4)
    feats = [torch.randn(2, 3, 64, 2, 2), torch.randn(2, 3, 64, 4, 4), torch.randn(2, 3, 32, 4, 4)]
    out = fpn(feats)
    assert out.shape == (2, 3, 4, 16)
    coarse = [feats[0] + 1.0, *feats[1:]]
    assert not torch.allclose(fpn(coarse), out)  # the top-down path carries the coarsest scale


def test_time_only_3d_convolutions_run_as_2d_with_the_same_outputs_and_gradients():
    import copy

    from torch import nn

    from mvla_rl.imagination.world_model import TemporalConv

    wm = _model()
    ours = wm.unet
    temporal = [m for m in ours.modules() if isinstance(m, TemporalConv)]
    assert len(temporal) == 16 and not [m for m in ours.modules() if type(m) is nn.Conv3d]
    theirs = copy.deepcopy(ours)
    for m in theirs.modules():
        if isinstance(m, TemporalConv):
            m.__class__ = nn.Conv3d  # diffusers' own layer, with the same weights
    assert ours.state_dict().keys() == theirs.state_dict().keys()
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, ours.config.in_channels, 8, 8, generator=gen)
    tau, ctx, ids = (
        torch.tensor([10, 50]),
        torch.randn(2, 1, wm.cfg.text_width, generator=gen),
        torch.zeros(2, 3),
    )
    a, b = ours(x, tau, ctx, ids).sample, theirs(x, tau, ctx, ids).sample
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    a.square().sum().backward()
    b.square().sum().backward()
    # float sums in another order: each parameter's gradient close against the gradients' scale
    scale = max(float(q.grad.abs().max()) for q in theirs.parameters())
    for (name, p), q in zip(ours.named_parameters(), theirs.parameters(), strict=True):
        assert float((p.grad - q.grad).abs().max()) <= 1e-5 * scale, name


def _tiny_svd(root) -> tuple[UNetSpatioTemporalConditionModel, AutoencoderKLTemporalDecoder]:
    """A tiny checkpoint in Stable Video Diffusion's layout (unet/, vae/), saved with
    ``save_pretrained`` as real SVD weights are."""
    torch.manual_seed(1)
    unet = UNetSpatioTemporalConditionModel(
        sample_size=4,
        in_channels=8,  # SVD: 4 noisy latent channels, then the conditioning image's 4
        out_channels=4,
        down_block_types=("CrossAttnDownBlockSpatioTemporal", "DownBlockSpatioTemporal"),
        up_block_types=("UpBlockSpatioTemporal", "CrossAttnUpBlockSpatioTemporal"),
        block_out_channels=(32, 32),
        layers_per_block=1,
        cross_attention_dim=24,
        num_attention_heads=(2, 2),
        addition_time_embed_dim=8,
        projection_class_embeddings_input_dim=24,
    )
    vae = AutoencoderKLTemporalDecoder(
        down_block_types=("DownEncoderBlock2D",) * 3, block_out_channels=(32, 32, 32), latent_channels=4
    )
    unet.save_pretrained(root / "unet")
    vae.save_pretrained(root / "vae")
    return unet.eval(), vae.eval()


def test_svd_weights_load_from_a_local_directory(tmp_path):
    unet, vae = _tiny_svd(tmp_path / "svd")
    cfg = WorldModelConfig(horizon=3, image_size=32, past_frames=1, pretrained=str(tmp_path / "svd"))
    wm = LatentVideoWorldModel(cfg).eval()
    pipe = WorldModelPipeline(wm)
    assert isinstance(wm.vae, AutoencoderKLTemporalDecoder)
    assert wm.cfg.text_width == 24 and wm.feature_channels == [32, 32, 32] and wm.latent_size == 8
    saved = unet.state_dict()
    for k, v in wm.unet.state_dict().items():
        if not k.startswith("conv_in"):
            torch.testing.assert_close(v, saved[k], rtol=0, atol=0, msg=k)
    w = wm.unet.conv_in.weight
    assert w.shape[1] == 12  # noisy, previous frame, current frame
    torch.testing.assert_close(w[:, :4], saved["conv_in.weight"][:, :4])
    torch.testing.assert_close(w[:, 8:], saved["conv_in.weight"][:, 4:])
    assert not w[:, 4:8].any()  # the previous frame's channels start at zero
    # so the loaded UNet computes what SVD's did on [noisy, current], whatever the previous frame
    noisy, past, cur = (
        torch.randn(2, 3, 4, 8, 8, generator=torch.Generator().manual_seed(i)) for i in range(3)
    )
    tau, ctx, ids = torch.tensor([10, 50]), torch.randn(2, 1, 24), torch.zeros(2, 3)
    with torch.no_grad():
        ours = wm.unet(torch.cat([noisy, past, cur], 2), tau, ctx, ids).sample
        theirs = unet(torch.cat([noisy, cur], 2), tau, ctx, ids).sample
    torch.testing.assert_close(ours, theirs)
    frames = _frames(2, 2)
    with torch.no_grad():
        assert pipe.imagine(frames, ["a", "b"], steps=1).shape == (2, 3, 3, 32, 32)
        torch.testing.assert_close(
            wm.encode(frames[:, 1]),
            vae.encode(frames[:, 1].float() / 127.5 - 1).latent_dist.mean * vae.config.scaling_factor,
        )
        # SVD's temporal decoder is told each clip's length (3 frames), not handed them one by one
        z = torch.randn(2, 3, 4, 8, 8, generator=torch.Generator().manual_seed(3))
        theirs = vae.decode(z.flatten(0, 1) / vae.config.scaling_factor, num_frames=3).sample
        torch.testing.assert_close(wm.decode(z), ((theirs.clamp(-1, 1) + 1) / 2).view(2, 3, 3, 32, 32))
    wm.train()
    (wm.vae_loss(_frames(2, 3)) + wm.loss(frames, _frames(2, 3, seed=1), ["a", "b"])).backward()
    assert wm.unet.conv_in.weight.grad[:, 4:8].abs().sum() > 0  # adaptation can learn to read it
    with pytest.raises(FileNotFoundError, match="no unet/config.json"):
        LatentVideoWorldModel(WorldModelConfig(image_size=32, pretrained=str(tmp_path)))
    with pytest.raises(ValueError, match="image_size is None"):
        LatentVideoWorldModel(WorldModelConfig())
