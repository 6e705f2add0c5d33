"""Memory bank tensor ops and retrieval, on hand-built banks."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from tensordict import TensorDict

from mvla_rl.config import MemoryConfig
from mvla_rl.memory import PerceptualCognitiveMemory, bank, retrieval
from mvla_rl.memory.retrieval import MemoryStream, RetrievalLayer


def _entries(vectors: list[list[float]]) -> torch.Tensor:
    """One batch row, one token per entry: [1, L, 1, D]."""
    return torch.tensor(vectors, dtype=torch.float32)[None, :, None, :]


def test_merge_averages_exactly_the_most_similar_adjacent_pair():
    # adjacent cosines: (e0,e1)=0, (e1,e2)=0.8, (e2,e3)=0.6; with the new entry (e3,new)=0
    entries = _entries([[1, 0], [0, 1], [0.6, 0.8], [1, 0]])
    times = torch.tensor([[0.0, 1.0, 2.0, 3.0]])
    valid = torch.ones(1, 4, dtype=torch.bool)
    new = torch.tensor([[[0.0, 1.0]]])
    out, t, v = bank.write(entries, times, valid, new, torch.tensor([4]), "merge", "earliest")
    expected = _entries([[1, 0], [0.3, 0.9], [1, 0], [0, 1]])
    torch.testing.assert_close(out, expected)
    assert t.tolist() == [[0.0, 1.0, 3.0, 4.0]] and v.all()
    _, t_mean, _ = bank.write(entries, times, valid, new, torch.tensor([4]), "merge", "mean")
    assert t_mean.tolist() == [[0.0, 1.5, 3.0, 4.0]]


def test_fifo_drops_the_oldest_and_a_free_slot_is_filled_first():
    entries = _entries([[1, 0], [0, 1], [2, 2]])
    times = torch.tensor([[5.0, 6.0, 7.0]])
    out, t, _ = bank.write(
        entries,
        times,
        torch.ones(1, 3, dtype=torch.bool),
        torch.tensor([[[9.0, 9.0]]]),
        torch.tensor([8]),
        "fifo",
    )
    torch.testing.assert_close(out, _entries([[0, 1], [2, 2], [9, 9]]))
    assert t.tolist() == [[6.0, 7.0, 8.0]]
    valid = torch.tensor([[True, False, False]])
    out, t, v = bank.write(entries, times, valid, torch.tensor([[[9.0, 9.0]]]), torch.tensor([8]), "merge")
    torch.testing.assert_close(out[0, :2], _entries([[1, 0], [9, 9]])[0])
    assert v.tolist() == [[True, True, False]] and t[0, 1] == 8


def test_capacity_is_never_exceeded_and_times_stay_ordered():
    torch.manual_seed(0)
    b, cap = 5, 4
    entries, times = torch.zeros(b, cap, 3, 8), torch.zeros(b, cap)
    valid = torch.zeros(b, cap, dtype=torch.bool)
    for step in range(20):
        entries, times, valid = bank.write(
            entries, times, valid, torch.randn(b, 3, 8), torch.full((b,), step)
        )
        assert (valid.sum(-1) == min(step + 1, cap)).all()
        assert (times[:, 1:] > times[:, :-1])[valid[:, 1:]].all()  # strictly in time order
        assert (times <= step).all()


def test_retrieval_attention_matches_torch_multihead_attention():
    # the layer runs nn.MultiheadAttention's parameters through SDPA directly: same outputs,
    # same padding semantics, same head-averaged weights
    torch.manual_seed(0)
    layer = RetrievalLayer(16, heads=4).eval()
    q, k, v = torch.randn(3, 5, 16), torch.randn(3, 12, 16), torch.randn(3, 12, 16)
    padding = torch.zeros(3, 12, dtype=torch.bool)
    padding[1, 6:] = True
    for ignore in (None, padding):
        h, reference_weights = layer.attn(q, k, v, key_padding_mask=ignore, need_weights=True)
        reference = layer.norm1(q + h)
        reference = layer.norm2(reference + layer.ffn(reference))
        fast, none = layer(q, k, v, ignore)
        out, weights = layer(q, k, v, ignore, need_weights=True)
        assert none is None
        torch.testing.assert_close(fast, reference)
        torch.testing.assert_close(out, reference)
        torch.testing.assert_close(weights, reference_weights)
    assert weights[1, :, 6:].abs().max() == 0  # padded keys get no attention


def test_shared_qk_ties_the_key_projection_to_the_query_one_and_looks_up_by_content():
    torch.manual_seed(0)
    layer = RetrievalLayer(16, heads=4, shared_qk=True).eval()
    tied = copy.deepcopy(layer)  # separate projections whose key rows are the query rows
    tied.shared_qk = False
    with torch.no_grad():
        tied.attn.in_proj_weight[16:32] = tied.attn.in_proj_weight[:16]
        tied.attn.in_proj_bias[16:32] = tied.attn.in_proj_bias[:16]
    q, k = torch.randn(3, 5, 16), torch.randn(3, 12, 16)
    torch.testing.assert_close(layer(q, k, k, None)[0], tied(q, k, k, None)[0])
    stored = torch.randn(256, 12, 16)
    current = stored[:, :4] + 0.1 * torch.randn(256, 4, 16)  # 4 tokens like 4 of the stored ones
    hits = {}
    for shared in (True, False):
        torch.manual_seed(1)
        untrained = RetrievalLayer(16, heads=4, shared_qk=shared).eval()
        _, weights = untrained(current, stored, stored, None, need_weights=True)
        hits[shared] = float((weights.argmax(-1) == torch.arange(4)).float().mean())
    assert hits[True] > 0.8 and hits[False] < 0.3, hits  # chance: 1 in 12


def test_empty_bank_retrieves_the_current_tokens():
    torch.manual_seed(0)
    for fusion in ("gate", "add"):
        stream = MemoryStream(16, layers=2, heads=4, fusion=fusion, timestep_encoding=True)
        x = torch.randn(2, 5, 16)
        out, _ = stream(x, torch.randn(2, 4, 5, 16), torch.zeros(2, 4), torch.zeros(2, 4, dtype=torch.bool))
        torch.testing.assert_close(out, x)
        valid = torch.tensor([[True, False, False, False], [False] * 4])
        out, _ = stream(x, torch.randn(2, 4, 5, 16), torch.zeros(2, 4), valid)
        assert not torch.allclose(out[0], x[0]) and torch.allclose(out[1], x[1])


def test_a_full_bank_retrieves_the_same_without_the_attention_mask():
    # a batch of full banks skips the padding mask; a row gets the same result beside a
    # partly filled row (masked path) and an empty one (replaced by the current tokens)
    torch.manual_seed(0)
    for fusion in ("gate", "add"):
        stream = MemoryStream(16, layers=2, heads=4, fusion=fusion, timestep_encoding=True).eval()
        x, entries, times = torch.randn(3, 5, 16), torch.randn(3, 4, 5, 16), torch.rand(3, 4) * 10
        valid = torch.tensor([[True] * 4, [True, True, False, False], [False] * 4])
        mixed, _ = stream(x, entries, times, valid)
        alone, _ = stream(x[:1], entries[:1], times[:1], valid[:1])
        torch.testing.assert_close(alone, mixed[:1])
        torch.testing.assert_close(mixed[2], x[2])
        # row 1's two entries alone form a full bank: the mask left them exactly these
        partial, _ = stream(x[1:2], entries[1:2, :2], times[1:2, :2], valid[1:2, :2])
        torch.testing.assert_close(partial, mixed[1:2])


def test_a_filling_bank_reads_its_used_slots_only_with_the_same_result_weights_and_gradients(monkeypatch):
    """Retrieval skips the slots past every row's last entry; against reading all L slots
    (masked) the output, the attention per entry and every gradient are the same, for
    rows with gaps (not compact) and an empty row, and garbage in the skipped slots."""
    torch.manual_seed(0)
    stream = MemoryStream(16, layers=2, heads=4, fusion="gate", timestep_encoding=True)
    x = torch.randn(3, 5, 16, requires_grad=True)
    entries, times = torch.randn(3, 8, 5, 16, requires_grad=True), torch.rand(3, 8) * 10
    valid = torch.zeros(3, 8, dtype=torch.bool)
    valid[0, :3] = True
    valid[1, [0, 4]] = True  # a gap: the used slots run to the last valid one
    assert retrieval.occupied(valid) == 5 and retrieval.occupied(valid[2:]) == 1

    def run() -> tuple[torch.Tensor, ...]:
        out, weights = stream(x, entries, times, valid, need_weights=True)
        return out, weights, *torch.autograd.grad(out.square().sum(), [x, entries, *stream.parameters()])

    fast = run()
    monkeypatch.setattr(retrieval, "occupied", lambda v: v.shape[1])
    every = run()
    assert fast[1].shape == (3, 8) and fast[1][:, 5:].abs().max() == 0
    for a, b in zip(fast, every, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert fast[3][:, 5:].abs().max() == 0  # no gradient reaches a skipped slot


def test_is_init_clears_only_the_environments_that_reset():
    torch.manual_seed(0)
    mem = PerceptualCognitiveMemory(MemoryConfig(length=3), n_tokens=4, perceptual_width=8, cognitive_width=8)
    state = mem.empty((3,))
    feats = {"perceptual": torch.randn(3, 4, 8), "cognitive": torch.randn(3, 8)}
    for _ in range(2):
        td = TensorDict(
            {"vla_features": feats, "is_init": torch.zeros(3, 1, dtype=torch.bool), "memory": state}, [3]
        )
        state = mem(td)["next", "memory"]
    td = TensorDict(
        {"vla_features": feats, "is_init": torch.tensor([[False], [True], [False]]), "memory": state}, [3]
    )
    after = mem(td)["next", "memory"]
    assert after["perceptual_valid"].sum(-1).tolist() == [3, 1, 3]
    assert after["step"].squeeze(-1).tolist() == [3, 1, 3]
    assert after["cognitive_time"][1].tolist() == [0.0, 0.0, 0.0]
    torch.testing.assert_close(after["perceptual"][0, :2], state["perceptual"][0, :2])


def test_written_entries_are_detached():
    mem = PerceptualCognitiveMemory(MemoryConfig(length=2), n_tokens=2, perceptual_width=4, cognitive_width=4)
    p = torch.randn(1, 2, 4, requires_grad=True)
    td = TensorDict({"vla_features": {"perceptual": p, "cognitive": torch.randn(1, 4)}}, [1])
    out = mem(td)
    assert out["vla_features", "perceptual_mem"].requires_grad
    assert not out["next", "memory", "perceptual"].requires_grad


def test_backprop_writes_lets_a_later_loss_reach_the_recalled_frame():
    # two steps in time order: the second step's output depends on the first frame only
    # through the bank, so the first frame gets a gradient exactly when writes keep it
    for backprop in (False, True):
        torch.manual_seed(0)
        cfg = MemoryConfig(length=2, backprop_writes=backprop)
        mem = PerceptualCognitiveMemory(cfg, n_tokens=2, perceptual_width=4, cognitive_width=4)
        p = torch.randn(1, 2, 2, 4, requires_grad=True)
        c = torch.randn(1, 2, 4)
        is_init = torch.tensor([[True, False]])
        pm, cm, _ = mem.sequence(p, c, is_init, mem.empty((1,)))
        (pm[:, 1].sum() + cm[:, 1].sum()).backward()
        first_frame = p.grad[0, 0].abs().sum()
        assert (first_frame > 0) == backprop
        assert p.grad[0, 1].abs().sum() > 0


def test_query_initialised_keys_start_as_a_content_lookup_and_then_learn_apart():
    stored = torch.randn(256, 12, 16, generator=torch.Generator().manual_seed(2))
    current = stored[:, :4] + 0.1 * torch.randn(256, 4, 16, generator=torch.Generator().manual_seed(3))
    hits = {}
    for init in ("query", "random"):
        torch.manual_seed(1)
        layer = RetrievalLayer(16, heads=4, key_init=init).eval()
        _, weights = layer(current, stored, stored, None, need_weights=True)
        hits[init] = float((weights.argmax(-1) == torch.arange(4)).float().mean())
    assert hits["query"] > 0.8 and hits["random"] < 0.3, hits  # chance: 1 in 12
    torch.manual_seed(1)
    layer = RetrievalLayer(16, heads=4, key_init="query")
    w = layer.attn.in_proj_weight
    torch.testing.assert_close(w[16:32], w[:16])
    layer(current[:2], stored[:2], stored[:2], None)[0].square().sum().backward()
    assert not torch.allclose(w.grad[16:32], w.grad[:16])  # separate parameters: untied after init
    with pytest.raises(ValueError, match="unknown memory.key_init 'copy'"):
        RetrievalLayer(16, heads=4, key_init="copy")


def test_qk_norm_bounds_the_scores_by_the_learnable_temperature():
    torch.manual_seed(0)
    layer = RetrievalLayer(16, heads=4, qk_norm=True).eval()
    assert torch.allclose(layer.log_temperature.exp(), torch.full((4, 1, 1), 2.0))  # sqrt(16 / 4)
    q, k = 100 * torch.randn(2, 3, 16), 100 * torch.randn(2, 7, 16)  # large inputs: bounded scores anyway
    _, weights = layer(q, k, k, None, need_weights=True)
    ratio = weights.amax(-1) / weights.amin(-1)
    assert float(ratio.max()) <= math.exp(2 * 2.0) + 1e-3  # cosine in [-1, 1] times 2, per head
    fast, _ = layer(q, k, k, None)  # the fused kernel computes the same attention
    slow, _ = layer(q, k, k, None, need_weights=True)
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-5)
    with torch.no_grad():
        layer.log_temperature.fill_(math.log(50.0))  # sharper: the best key takes nearly all
    _, sharp = layer(q, k, k, None, need_weights=True)
    assert float(sharp.amax(-1).mean()) > float(weights.amax(-1).mean())


def test_token_positions_make_a_query_initialised_retrieval_look_up_the_token_at_its_place():
    """Frames whose tokens all look alike (the shell game's cups): content cannot tell the
    stored tokens apart, their places can."""
    n, width = 16, 64
    g = torch.Generator().manual_seed(0)
    stored = torch.nn.functional.layer_norm(torch.randn(64, 4, 1, width, generator=g), (width,))
    entries = stored.expand(-1, -1, n, -1) + 0.05 * torch.randn(64, 4, n, width, generator=g)
    x = entries[:, -1] + 0.05 * torch.randn(64, n, width, generator=g)
    same_place = {}
    for positions in (0, n):
        torch.manual_seed(1)
        stream = MemoryStream(
            width,
            layers=1,
            heads=4,
            fusion="gate",
            timestep_encoding=False,
            key_init="query",
            token_positions=positions,
        ).eval()
        values, keys = stream._keys_values(entries, torch.zeros(64, 4))
        _, weights = stream.layers[0](x, keys, values, None, True, stream.position)
        per_place = weights.view(64, n, 4, n).sum(2)  # [B, query place, stored place]
        same_place[positions] = float(per_place.diagonal(dim1=1, dim2=2).mean())
    assert same_place[n] > 0.25 and same_place[0] < 0.15, same_place  # chance: 1 / 16
    assert MemoryStream(width, 1, 4, "gate", False).position is None  # off: the paper's keys
    mem = PerceptualCognitiveMemory(MemoryConfig(token_position=True), n, width, 32)
    assert mem.stream["perceptual"].position.shape == (n, width)
    assert mem.stream["cognitive"].position is None  # one token: no places to tell apart


@pytest.mark.parametrize(("bias", "share"), [(0.0, 0.5), (2.0, 0.8808), (-2.0, 0.1192)])
def test_the_gate_bias_sets_the_retrieved_tokens_initial_share(bias, share):
    torch.manual_seed(0)
    stream = MemoryStream(16, layers=1, heads=4, fusion="gate", timestep_encoding=False, gate_bias=bias)
    x = torch.randn(2, 5, 16)
    entries = torch.randn(2, 4, 5, 16)
    out, _ = stream(x, entries, torch.zeros(2, 4), torch.ones(2, 4, dtype=torch.bool))
    h = x
    for layer in stream.layers:
        h, _ = layer(h, entries.flatten(1, 2), entries.flatten(1, 2), None)
    g = (out - x) / (h - x)  # out = g h + (1 - g) x
    # the gate's weights start near zero (std 1e-3): its bias alone sets the share, to a few 1e-3
    torch.testing.assert_close(g, torch.full_like(g, share), rtol=0, atol=1e-2)
    assert abs(float(g.mean()) - share) < 1e-3


def test_a_full_banks_traced_retrieval_equals_the_eager_one_and_partial_banks_run_eager():
    torch.manual_seed(0)
    eager = MemoryStream(16, layers=2, heads=4, fusion="gate", timestep_encoding=True)
    traced = copy.deepcopy(eager)
    traced.full_bank.backend = "torchscript"
    eager.eval(), traced.eval()
    x, entries, times = torch.randn(2, 5, 16), torch.randn(2, 4, 5, 16), torch.rand(2, 4) * 10
    full = torch.ones(2, 4, dtype=torch.bool)
    partial = torch.tensor([[True, True, False, False], [True, False, False, False]])
    with torch.no_grad():
        for _ in range(2):  # traced, then from the graph
            torch.testing.assert_close(
                traced(x, entries, times, full)[0], eager(x, entries, times, full)[0], rtol=1e-5, atol=1e-5
            )
        torch.testing.assert_close(
            traced(x, entries, times, partial)[0], eager(x, entries, times, partial)[0]
        )
    assert len(traced.full_bank._graphs) == 1  # the partial bank took the eager path
    out, _ = traced(x, entries, times, full)  # gradients on: eager, differentiable
    assert out.requires_grad
