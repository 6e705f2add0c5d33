"""Imagination features cached beside a dataset equal the online ones, and training uses them."""

from __future__ import annotations

import torch

from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from mvla_rl.data.sampling import history_indices
from mvla_rl.imagination.cache import cache_path, load_features, precompute_features
from mvla_rl.training.imitation import BatchBuilder, FrameTable
from tests.test_imagination import _pp_policy


def test_cached_features_equal_online_ones_and_give_the_same_loss(tmp_path):
    data = collect_demos(
        DemoConfig(tasks=["InterceptMedium"], episodes=2, image_size=32, out_dir=str(tmp_path / "d")), False
    )
    policy = _pp_policy(refresh=1)
    path = precompute_features(
        data, policy.imagination, batch=7, progress=False
    )  # batches cut across episodes
    cached = load_features(path)
    frames = DemoDataset(data).frames
    rows = torch.tensor([0, 5, len(frames) - 1])
    last_two = history_indices(frames["episode"], 2)[rows]  # the world model reads [previous, current]
    online = policy.imagination.features(
        frames["observation", "image"][last_two], [frames["language_instruction"].tolist()[i] for i in rows]
    )
    for c, o in zip(cached, online, strict=True):
        torch.testing.assert_close(c[rows], o, rtol=1e-4, atol=1e-5)
    assert precompute_features(data, policy.imagination) == path  # found, not recomputed

    table = FrameTable([str(data)])
    build = BatchBuilder(table, policy.config, augment=None)
    idx = torch.arange(8).view(2, 4)
    is_init = torch.zeros(2, 4, dtype=torch.bool)
    is_init[:, 0] = True
    batch = build(idx, is_init)
    torch.manual_seed(0)
    loss_online, _ = policy.loss(batch)
    table.attach_features(policy.imagination, progress=False)
    calls = []
    hook = policy.imagination.world_model.unet.register_forward_hook(lambda *a: calls.append(1))
    torch.manual_seed(0)
    loss_cached, _ = policy.loss(build(idx, is_init))
    hook.remove()
    assert calls == []  # the world model did not run
    torch.testing.assert_close(loss_cached, loss_online, rtol=1e-4, atol=1e-5)

    with torch.no_grad():  # another world model (or setting) never reads this cache
        next(policy.imagination.world_model.parameters()).add_(1.0)
    assert cache_path(data, policy.imagination) != path
