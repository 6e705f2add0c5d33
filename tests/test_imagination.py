"""Imagination former and memory-guided integration, on hand-made latents."""

from __future__ import annotations

import pytest
import torch

from mvla_rl.imagination import ImaginationFormer, MemoryGuidedIntegration


def test_former_attends_per_step_then_mixes_steps():
    torch.manual_seed(0)
    former = ImaginationFormer(horizon=3, queries=2, width=16, heads=2).eval()
    z = torch.randn(2, 3, 5, 16)
    out = former(z)
    assert out.shape == (2, 3, 2, 16)
    # spatial attention is over a step's tokens: their order within a step does not matter
    torch.testing.assert_close(former(z[:, :, torch.randperm(5)]), out)
    # temporal attention mixes steps: changing the last imagined step changes the first step's output
    z2 = z.clone()
    z2[:, 2] += 1.0
    assert not torch.allclose(former(z2)[:, 0], out[:, 0])
    # and the batch rows stay independent
    torch.testing.assert_close(former(z2)[1:], former(torch.cat([z[:1], z2[1:]]))[1:])
    with pytest.raises(ValueError, match="expected 3 imagined steps"):
        former(torch.randn(1, 4, 5, 16))


def test_temporal_embedding_tells_the_steps_apart():
    torch.manual_seed(0)
    former = ImaginationFormer(horizon=2, queries=1, width=8, heads=2).eval()
    with torch.no_grad():
        former.queries.copy_(former.queries[:1].expand(2, -1, -1))  # the same query for both steps
    same = torch.randn(1, 1, 4, 8).expand(1, 2, 4, 8)  # both steps imagine the same tokens
    out = former(same)
    assert not torch.allclose(out[:, 0], out[:, 1])  # only e_time differs between them


def test_integration_gate_and_add_follow_the_equations():
    torch.manual_seed(0)
    p, z = torch.randn(2, 6, 16), torch.randn(2, 3, 4, 16)
    gated = MemoryGuidedIntegration(16, 2)
    with torch.no_grad():
        for layer in (gated.gate[0], gated.gate[2]):
            layer.weight.zero_()
    h = gated.imagined(p, z)
    torch.testing.assert_close(gated(p, z), 0.5 * p + 0.5 * h)  # g = sigmoid(0)
    add = MemoryGuidedIntegration(16, 2, mode="add")
    torch.testing.assert_close(add(p, z), p + add.imagined(p, z))
    # the imagined tokens are a set for cross-attention: their order does not matter
    perm = z.flatten(1, 2)[:, torch.randperm(12)].reshape(2, 3, 4, 16)
    torch.testing.assert_close(gated(p, perm), gated(p, z))
    with pytest.raises(ValueError, match="unknown integration"):
        MemoryGuidedIntegration(16, 2, mode="concat")


def _pp_policy(refresh: int):
    from tests.policy_utils import tiny_policy

    small = {
        "vae_channels": (8, 16, 16),
        "unet_channels": (32, 32),
        "text_width": 16,
        "heads": 2,
        "queries": 2,
    }
    return tiny_policy(imagination={"enabled": True, "refresh": refresh, "horizon": 2, "tokens": 4, **small})


def test_imagination_is_recurrent_state_refreshed_every_n_calls_and_on_reset():
    from tests.policy_utils import obs

    policy = _pp_policy(refresh=2)
    calls, inputs = [], []
    policy.imagination.world_model.unet.register_forward_hook(lambda m, a, o: calls.append(a[0].shape[0]))
    wm = policy.imagination.world_model
    condition = wm.condition
    wm.condition = lambda frames: inputs.append(frames) or condition(frames)  # what the world model reads
    frames = torch.randint(
        0, 256, (5, 2, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    td = obs(frames[0], ["push", "pull"], [True, True])
    td.update(policy.initial_state((2,)))
    ages, latents = [], []
    for i in range(5):
        td.set(("observation", "image"), frames[i])
        td.set("is_init", torch.tensor([[i == 0], [i in (0, 3)]]))  # env 1 resets at call 3
        out = policy(td.clone())
        ages.append(out["next", "imagination", "age"].squeeze(-1).tolist())
        latents.append(out["next", "imagination", "latents"])
        td.update(out["next"].select("memory", "execution", "imagination"))
    assert ages == [[1, 1], [2, 2], [1, 1], [2, 1], [1, 2]]
    assert calls == [2, 2, 1, 1]  # rows refreshed per call: both, both, env 1 (reset), env 0
    # it reads [previous, current] frames: the current one twice at a reset, the past carried between
    torch.testing.assert_close(inputs[0], torch.stack([frames[0], frames[0]], 1))
    torch.testing.assert_close(inputs[1], torch.stack([frames[1], frames[2]], 1))  # call 2, both
    torch.testing.assert_close(inputs[2], torch.stack([frames[3][1], frames[3][1]])[None])  # env 1 reset
    torch.testing.assert_close(inputs[3], torch.stack([frames[3][0], frames[4][0]])[None])  # env 0, call 4
    torch.testing.assert_close(latents[1], latents[0])  # carried between refreshes
    assert not torch.allclose(latents[2][0], latents[1][0])


def test_memoryvla_pp_trains_the_former_not_the_frozen_world_model():
    from tests.test_policy_learning import _episode_batch

    policy = _pp_policy(refresh=1).train()
    batch = _episode_batch(torch.tensor([0, 1]))
    with pytest.raises(KeyError, match="imagination_frames"):
        policy.loss(batch)
    images = batch["observation", "image"]  # each frame's [previous, current], the first padded
    batch["imagination_frames"] = torch.stack([images[:, [0, 0]], images[:, [0, 1]]], 1)
    loss, _ = policy.loss(batch)
    loss.backward()
    assert all(p.grad is None for p in policy.imagination.world_model.parameters())
    assert policy.imagination.former.queries.grad is not None
    assert policy.imagination.integration.attn.in_proj_weight.grad.abs().sum() > 0
