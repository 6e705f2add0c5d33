"""The latent video world model (SVD UNet class), partial-denoising features and the FPN."""

from __future__ import annotations

import pytest
import torch

from mvla_rl.imagination.world_model import FeaturePyramid, LatentVideoWorldModel, WorldModelConfig


def _model() -> LatentVideoWorldModel:
    torch.manual_seed(0)
    return LatentVideoWorldModel(WorldModelConfig(horizon=3, image_size=32, vae_channels=(8, 16, 16)))


def _frames(b: int, k: int | None = None, seed: int = 0) -> torch.Tensor:
    shape = (b, 3, 32, 32) if k is None else (b, k, 3, 32, 32)
    return torch.randint(0, 256, shape, dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def test_losses_train_and_imagination_has_the_right_shape():
    wm = _model()
    current, future = _frames(2, 2), _frames(2, 3, seed=1)  # [previous, current], then 3 future frames
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)
    first = None
    for _ in range(15):
        loss = wm.vae_loss(future) + wm.loss(current, future, ["move", "push"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = loss.item() if first is None else first
    assert loss.item() < first
    frames = wm.imagine(current, ["move", "push"], steps=2, generator=torch.Generator().manual_seed(0))
    assert frames.shape == (2, 3, 3, 32, 32) and 0 <= frames.min() and frames.max() <= 1


def test_imagination_is_the_current_frame_plus_the_decoded_change():
    wm = _model().eval()
    frames = _frames(2, 2)
    with torch.no_grad():
        torch.nn.init.zeros_(wm.unet.conv_out.weight)
        torch.nn.init.zeros_(wm.unet.conv_out.bias)
        still = wm.imagine(frames, ["a", "b"], steps=1)  # predicts no change: the current frame, exactly
        current = frames[:, -1].float() / 255
        torch.testing.assert_close(still, current[:, None].expand_as(still))
        torch.nn.init.constant_(wm.unet.conv_out.bias, 0.5)
        z = wm.encode(frames[:, -1])[:, None]
        change = torch.full((2, 3, *z.shape[2:]), 0.5)
        expected = (current[:, None] + wm.decode(z + change) - wm.decode(z)).clamp(0, 1)
        torch.testing.assert_close(wm.imagine(frames, ["a", "b"], steps=1), expected)


def test_features_are_multiscale_and_fixed_by_the_noise_seed():
    wm = _model().eval()
    current = _frames(2, 2)
    moved = current.clone()
    moved[:, 0] = _frames(2, seed=9)  # the same current frame after another previous one
    with torch.no_grad():
        a = wm.features(current, ["a", "b"], steps=1, generator=torch.Generator().manual_seed(5))
        b = wm.features(current, ["a", "b"], steps=1, generator=torch.Generator().manual_seed(5))
        c = wm.features(current, ["a", "b"], steps=3, generator=torch.Generator().manual_seed(5))
        m = wm.features(moved, ["a", "b"], steps=1, generator=torch.Generator().manual_seed(5))
        with pytest.raises(ValueError, match=r"last 2 frames as \[B, 2, 3, 32, 32\]"):
            wm.features(current[:, 1], ["a", "b"])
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
