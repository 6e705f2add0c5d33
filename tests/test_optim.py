"""The recipes' AdamW: fused where the kernel applies, the same update as the default."""

from __future__ import annotations

import torch

from mvla_rl.training.optim import adamw, fusable


def _net() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.GELU(), torch.nn.Linear(7, 3))


def test_fused_adamw_updates_as_the_default_does():
    nets = [_net(), _net()]
    opts = [torch.optim.AdamW(nets[0].parameters(), lr=1e-2, weight_decay=0.1)]
    opts.append(adamw(nets[1].parameters(), lr=1e-2, weight_decay=0.1))
    assert opts[1].defaults["fused"] is True and not opts[0].defaults["fused"]
    x = torch.randn(16, 5)
    for _ in range(5):
        for net, opt in zip(nets, opts, strict=True):
            opt.zero_grad()
            net(x).square().mean().backward()
            opt.step()
    for a, b in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    moved = [p.detach() - q.detach() for p, q in zip(nets[1].parameters(), _net().parameters(), strict=True)]
    assert all(float(m.abs().max()) > 1e-3 for m in moved)  # five steps of lr 1e-2 moved every tensor


def test_parameter_groups_keep_their_settings_and_are_fused():
    a, b = _net(), _net()
    opt = adamw([{"params": a.parameters(), "lr": 1e-3}, {"params": iter(b.parameters()), "lr": 1e-4}])
    assert [g["lr"] for g in opt.param_groups] == [1e-3, 1e-4]
    assert [len(g["params"]) for g in opt.param_groups] == [4, 4] and opt.defaults["fused"] is True


def test_what_the_fused_kernel_cannot_take_gets_the_default():
    assert fusable([torch.zeros(2, requires_grad=True)])
    assert not fusable([])
    assert not fusable([torch.zeros(2, dtype=torch.float64, device="meta")])  # no fused kernel there
    assert not fusable([torch.zeros(2, dtype=torch.long)])
    opt = adamw([torch.zeros(2, device="meta", requires_grad=True)])
    assert not opt.defaults["fused"]
