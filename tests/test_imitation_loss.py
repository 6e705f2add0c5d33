"""The imitation loss as a TorchRL LossModule, in a user's own training loop."""

from __future__ import annotations

import torch
from torchrl.objectives import LossModule

from mvla_rl.training.loss import DiffusionImitationLoss
from tests.test_distributed import _batch, _policy


def test_the_loss_module_gives_the_policys_loss_and_carries_the_bank():
    policy = _policy()
    loss_fn = DiffusionImitationLoss(policy)
    assert isinstance(loss_fn, LossModule)
    batch = _batch()
    out = loss_fn(batch)
    loss, final = policy.loss(batch)
    torch.testing.assert_close(out["loss_diffusion"], loss)  # fixed diffusion draws: the same value
    assert out["final_state", "memory", "step"].squeeze(-1).tolist() == [3, 3, 3, 3]
    torch.testing.assert_close(out["final_state", "memory", "perceptual"], final["memory", "perceptual"])
    assert not out["final_state", "memory", "perceptual"].requires_grad  # no BPTT across steps
    carried = loss_fn(batch.exclude("is_init"), state=out["final_state"])  # stream: the bank goes on
    assert carried["final_state", "memory", "step"].squeeze(-1).tolist() == [6, 6, 6, 6]
    assert not torch.allclose(carried["loss_diffusion"], out["loss_diffusion"])  # the past matters


def test_a_few_steps_of_a_plain_torch_loop_lower_the_loss():
    policy = _policy()
    loss_fn = DiffusionImitationLoss(policy)
    opt = torch.optim.Adam(loss_fn.parameters(), lr=1e-3)
    batch = _batch()
    first = float(loss_fn(batch)["loss_diffusion"])
    for _ in range(20):
        out = loss_fn(batch)
        opt.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        opt.step()
    assert float(loss_fn(batch)["loss_diffusion"]) < 0.7 * first
