"""Imagination former and memory-guided integration, on hand-made latents."""

from __future__ import annotations

import copy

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
        "world_model": {  # one past frame: the encode and refresh counts below are for P = 1
            "past_frames": 1,
            "horizon": 2,
            "vae_channels": (8, 16, 16),
            "unet_channels": (32, 32),
            "text_width": 16,
        },
        "heads": 2,
        "queries": 2,
    }
    # eager UNet calls: the tests count them through a forward hook, which a traced graph skips
    return tiny_policy(
        imagination={
            "enabled": True,
            "refresh": refresh,
            "tokens": 4,
            **small,
        },
        execution={"compiled": "eager", "ensemble_chunks": 2},
    )


def _roll(policy, frames: torch.Tensor, resets: list[list[bool]]):
    """Step the policy over frames [T, B, 3, H, W] with the state carried; per call: the
    carried state, and how many frames the world model encoded and rows its UNet ran."""
    from tests.policy_utils import obs

    wm = policy.imagination.world_model
    encoded, unet = [], []
    encode = wm.encode
    wm.encode = lambda x: encoded.append(x) or encode(x)
    hook = wm.unet.register_forward_hook(lambda m, a, o: unet.append(a[0].shape[0]))
    b = frames.shape[1]
    texts = ["push", "pull"][:b]
    td = obs(frames[0], texts, [True] * b)
    td.update(policy.initial_state((b,)))
    states, per_call = [], []
    for i, reset in enumerate(resets):
        td.set(("observation", "image"), frames[i])
        td.set("is_init", torch.tensor(reset)[:, None])
        n_enc, n_unet = len(encoded), len(unet)
        out = policy(td.clone())
        states.append(out["next", "imagination"])
        per_call.append((sum(x.shape[0] for x in encoded[n_enc:]), sum(unet[n_unet:])))
        td.update(out["next"].select("memory", "execution", "imagination"))
    hook.remove()
    wm.encode = encode
    return states, per_call, texts


def _imagined(policy, previous: torch.Tensor, current: torch.Tensor, text: str) -> torch.Tensor:
    """The imagined latents of one frame from its pixels [3, H, W] (what training and the
    feature cache compute), to compare with those the policy carried."""
    with torch.no_grad():
        return policy.imagination.imagine(torch.stack([previous, current])[None], [text])[0]


def test_imagination_is_recurrent_state_refreshed_every_n_calls_and_on_reset():
    policy = _pp_policy(refresh=2)
    frames = torch.randint(
        0, 256, (5, 2, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    resets = [[True, True], [False, False], [False, False], [False, True], [False, False]]  # env 1 at call 3
    states, per_call, texts = _roll(policy, frames, resets)
    assert [s["age"].squeeze(-1).tolist() for s in states] == [[1, 1], [2, 2], [1, 1], [2, 1], [1, 2]]
    # rows refreshed per call: both, none, both, env 1 (reset), env 0; each frame a refresh reads
    # is encoded once (refresh 2: every frame is read by one)
    assert [u for _, u in per_call] == [2, 0, 2, 1, 1]
    assert [e for e, _ in per_call] == [2, 2, 2, 2, 2]
    latents = [s["latents"] for s in states]
    # each refresh imagines from [previous, current] (the current twice at a reset), as from pixels
    for call, env, previous in [(0, 0, 0), (0, 1, 0), (2, 0, 1), (2, 1, 1), (3, 1, 3), (4, 0, 3)]:
        expected = _imagined(policy, frames[previous, env], frames[call, env], texts[env])
        torch.testing.assert_close(latents[call][env], expected, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(latents[1], latents[0])  # carried between refreshes
    torch.testing.assert_close(latents[3][0], latents[2][0])
    torch.testing.assert_close(latents[4][1], latents[3][1])
    assert not torch.allclose(latents[2][0], latents[1][0])


def test_a_frame_is_encoded_only_when_a_refresh_reads_it():
    policy = _pp_policy(refresh=3)
    frames = torch.randint(
        0, 256, (7, 2, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    states, per_call, texts = _roll(policy, frames, [[i == 0, i in (0, 1)] for i in range(7)])
    # env 0 refreshes at calls 0, 3, 6 and encodes nothing at 1 and 4; env 1 resets at call
    # 1, refreshes at 1 and 4, and encodes nothing at 2 and 5: per call, the sum of the two
    assert [e for e, _ in per_call] == [2, 1, 1, 2, 1, 1, 2]
    _, alone, _ = _roll(policy, frames[:, :1], [[i == 0] for i in range(7)])
    assert [e for e, _ in alone] == [1, 0, 1, 1, 0, 1, 1]  # env 0 alone
    for call, env, previous in [(3, 0, 2), (6, 0, 5), (1, 1, 1), (4, 1, 3)]:
        expected = _imagined(policy, frames[previous, env], frames[call, env], texts[env])
        torch.testing.assert_close(states[call]["latents"][env], expected, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="'past' must hold the last 1 frames' latents"):
        from tests.policy_utils import obs

        td = obs(frames[0, :1], texts[:1], [False])
        td.update(policy.initial_state((1,)))
        td["imagination", "past"] = torch.zeros(1, 1, 3, 32, 32)  # pixels, not latents
        policy(td)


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


def test_the_traced_unet_gives_the_eager_features_and_training_runs_eager():
    policy = _pp_policy(refresh=1)
    traced = copy.deepcopy(policy)
    traced.imagination.world_model.unet_features.backend = "torchscript"
    frames = torch.randint(
        0, 256, (3, 2, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    texts = ["push", "pull", "push"]
    with torch.no_grad():
        eager = policy.imagination.features(frames, texts)
        for _ in range(2):  # traced, then from the graph
            for a, b in zip(traced.imagination.features(frames, texts), eager, strict=True):
                torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert len(traced.imagination.world_model.unet_features._graphs) == 1
    traced.imagination.world_model.train()
    assert not traced.imagination.world_model.unet_features.usable()


def test_a_rollout_with_the_traced_imagination_equals_the_eager_one():
    eager = _pp_policy(refresh=1)
    traced = copy.deepcopy(eager)
    im = traced.imagination
    for call in (im.world_model.unet_features, im.world_model.posterior_mean, im.head, im.integrate):
        call.backend = "torchscript"
    frames = torch.randint(
        0, 256, (3, 2, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(2)
    )
    resets = [[True, True], [False, False], [False, True]]
    with torch.no_grad():
        a, _, _ = _roll(eager, frames, resets)
        b, _, _ = _roll(traced, frames, resets)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x["latents"], y["latents"], rtol=1e-4, atol=1e-5)
    assert im.head._graphs and im.integrate._graphs and im.world_model.unet_features._graphs
    assert im.world_model.posterior_mean._graphs


def test_the_traced_encoder_gives_the_eager_latents_and_training_runs_eager():
    wm = _pp_policy(refresh=1).imagination.world_model
    eager = copy.deepcopy(wm)
    wm.posterior_mean.backend = "torchscript"
    frames = torch.randint(
        0, 256, (2, 3, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(3)
    )
    with torch.no_grad():
        want = eager.encode(frames)
        for _ in range(2):  # traced, then from the graph
            torch.testing.assert_close(wm.encode(frames), want, rtol=1e-4, atol=1e-5)
    assert want.shape[:2] == (2, 3) and want.abs().sum() > 0
    assert len(wm.posterior_mean._graphs) == 1
    wm.train()
    assert not wm.posterior_mean.usable()


def test_the_world_model_config_is_embedded_and_old_checkpoints_flat_keys_load():
    from mvla_rl.config import PolicyConfig, WorldModelConfig

    cfg = PolicyConfig.from_dict({"imagination": {"world_model": {"horizon": 2, "vae_channels": [8, 16]}}})
    assert isinstance(cfg.imagination.world_model, WorldModelConfig)
    assert cfg.imagination.world_model.horizon == 2 and cfg.imagination.world_model.vae_channels == (8, 16)
    legacy = {"enabled": True, "horizon": 3, "past_frames": 2, "world_model_path": "/svd", "tokens": 4}
    old = PolicyConfig.from_dict({"imagination": legacy})
    assert old.imagination.world_model == WorldModelConfig(horizon=3, past_frames=2, pretrained="/svd")
    assert old.imagination.tokens == 4 and old.imagination.enabled
    with pytest.raises(ValueError, match="unknown imagination config keys"):
        PolicyConfig.from_dict({"imagination": {"horizonn": 3}})
    with pytest.raises(ValueError, match=r"world_model.past_frames=-1 must be >= 0"):
        WorldModelConfig(past_frames=-1)


def test_a_world_model_image_size_other_than_the_policys_is_an_error():
    from tests.policy_utils import tiny_policy

    with pytest.raises(ValueError, match=r"world_model.image_size=64 but the policy sees 32 px"):
        tiny_policy(imagination={"enabled": True, "world_model": {"image_size": 64}})
