"""The compiled denoising step equals the eager one, and is used only where it is exact."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch

from mvla_rl.action.compiled import CompiledDenoiser
from mvla_rl.action.dit import DiT
from tests.policy_utils import obs, tiny_policy


def _dit(conditioning: str = "token") -> DiT:
    torch.manual_seed(0)
    dit = DiT(7, 4, 32, 2, 4, 24, 16, conditioning).eval()
    with torch.no_grad():  # off the zero-initialised output layers
        for p in dit.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return dit


def _inputs(rows: int = 2, repeat: int = 2):
    g = torch.Generator().manual_seed(1)
    b = rows * repeat
    return (
        torch.randn(b, 4, 7, generator=g),
        torch.randint(0, 100, (b,), generator=g),
        torch.randn(b, 24, generator=g),
        torch.randn(rows, 10, 16, generator=g),
    )


@pytest.mark.parametrize(
    ("backend", "conditioning"),
    [
        ("torchscript", "token"),
        ("torchscript", "adaln"),
        pytest.param("inductor", "token", marks=pytest.mark.slow),  # tens of seconds to compile
    ],
)
def test_the_compiled_step_equals_eager_for_each_input_shape(backend, conditioning):
    dit = _dit(conditioning)
    denoiser = CompiledDenoiser(dit, backend)
    with torch.no_grad():
        for rows, repeat in ((1, 2), (3, 2), (1, 1)):
            noisy, tau, c, p = _inputs(rows, repeat)
            kv = dit.perceptual_kv(p)
            torch.testing.assert_close(
                denoiser(noisy, tau, c, kv), dit.denoise(noisy, tau, c, kv), rtol=1e-4, atol=1e-4
            )
            other = noisy.flip(0)  # the same shape: the graph is reused, not a constant of the first call
            torch.testing.assert_close(
                denoiser(other, tau, c, kv), dit.denoise(other, tau, c, kv), rtol=1e-4, atol=1e-4
            )
    assert len(denoiser._graphs) == 3


def test_a_weight_change_rebuilds_the_graph_and_training_runs_eager():
    dit = _dit()
    denoiser = CompiledDenoiser(dit, "torchscript")
    noisy, tau, c, p = _inputs()
    with torch.no_grad():
        kv = dit.perceptual_kv(p)
        before = denoiser(noisy, tau, c, kv)
        dit.out.weight.mul_(2.0)  # as an optimiser step does, in place
        kv = dit.perceptual_kv(p)  # the next chain
        after = denoiser(noisy, tau, c, kv)
    torch.testing.assert_close(after, dit.denoise(noisy, tau, c, kv), rtol=1e-4, atol=1e-4)
    assert not torch.allclose(before, after)
    kv = dit.perceptual_kv(p)
    out = denoiser(noisy, tau, c, kv)  # gradients on: the eager step, differentiable
    assert out.requires_grad
    out.sum().backward()
    assert dit.out.weight.grad is not None
    dit.train()
    with torch.no_grad():
        assert not denoiser.usable()


def test_copies_and_pickles_drop_their_graphs_and_bad_backends_are_refused():
    policy = tiny_policy()
    td = obs(torch.zeros(2, 3, 32, 32, dtype=torch.uint8), ["a", "b"], [True, True], policy)
    with torch.no_grad():
        action = policy(td.clone())["action"]
    assert policy.expert.denoise._graphs  # the call compiled its step
    for other in (copy.deepcopy(policy), pickle.loads(pickle.dumps(policy))):
        assert not other.expert.denoise._graphs
        assert other.expert.denoise.model is other.expert.model
        with torch.no_grad():
            torch.testing.assert_close(other(td.clone())["action"], action)
    eager = tiny_policy(execution={"compiled": "eager", "ensemble_chunks": 2})
    with torch.no_grad():
        torch.testing.assert_close(eager(td.clone())["action"], action, rtol=1e-4, atol=1e-4)
    with pytest.raises(TypeError, match="execution.compiled='jit' must be one of"):
        tiny_policy(execution={"compiled": "jit"})


def test_flop_counting_sees_the_eager_operators_not_a_graph():
    from torch.utils.flop_counter import FlopCounterMode

    dit = _dit()
    denoiser = CompiledDenoiser(dit, "torchscript")
    noisy, tau, c, p = _inputs()
    with torch.no_grad():
        kv = dit.perceptual_kv(p)
        denoiser(noisy, tau, c, kv)  # a graph is built
        with FlopCounterMode(display=False) as counter:
            out = denoiser(noisy, tau, c, kv)
    assert counter.get_total_flops() > 0
    torch.testing.assert_close(out, dit.denoise(noisy, tau, c, kv))
