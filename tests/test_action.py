"""Diffusion expert (CFG, seeded DDIM, zero-init), normaliser and chunk execution."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from mvla_rl.action import ActionNormalizer, ChunkExecutor, DiffusionActionExpert
from mvla_rl.config import ActionConfig, ExecutionConfig


def _expert(**kw) -> DiffusionActionExpert:
    torch.manual_seed(0)
    return DiffusionActionExpert(ActionConfig(width=32, depth=2, heads=4, chunk=4, **kw), 16, 8)


def _randomise(expert):
    with torch.no_grad():
        for p in expert.parameters():
            p.add_(torch.randn_like(p) * 0.1)


def test_cfg_scale_one_is_the_conditional_prediction_in_one_batch():
    expert = _expert()
    _randomise(expert)
    x, tau = torch.randn(3, 4, 7), torch.tensor([5, 50, 99])
    p, c = torch.randn(3, 6, 8), torch.randn(3, 16)
    batches = []
    hook = expert.model.blocks[0].register_forward_hook(lambda m, args, out: batches.append(args[0].shape[0]))
    kv = expert.model.perceptual_kv(p)
    cond = expert.predict(x, tau, kv, c, scale=1.0)
    torch.testing.assert_close(cond, expert.model(x, tau, c, p))
    guided = expert.predict(x, tau, kv, c, scale=1.5)
    uncond = expert.model(x, tau, expert.null_cognitive.expand_as(c), p)
    torch.testing.assert_close(guided, uncond + 1.5 * (cond - uncond))
    hook.remove()
    assert batches == [3, 3, 6, 3]  # no doubling at scale 1; one doubled batch at 1.5


def test_seeded_ddim_sampling_is_reproducible():
    expert = _expert()
    _randomise(expert)
    p, c = torch.randn(2, 6, 8), torch.randn(2, 16)
    a = expert.sample(p, c, torch.Generator().manual_seed(3))
    b = expert.sample(p, c, torch.Generator().manual_seed(3))
    d = expert.sample(p, c, torch.Generator().manual_seed(4))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, d) and a.shape == (2, 4, 7) and a.abs().max() <= 1


def test_only_the_perception_output_projection_starts_at_zero_and_the_branch_learns():
    expert = _expert()
    attn = expert.model.blocks[0].perception_attn
    assert attn.out_proj.weight.abs().sum() == 0 and attn.in_proj_weight is None
    assert attn.q_proj_weight.abs().sum() > 0 and attn.k_proj_weight.abs().sum() > 0
    opt = torch.optim.SGD(expert.parameters(), lr=0.1)
    p, c, a = torch.randn(4, 6, 8), torch.randn(4, 16), torch.rand(4, 4, 7) * 2 - 1
    for _ in range(3):  # the final layer and the branch's output start at zero: 3 steps
        opt.zero_grad()
        expert.loss(p, c, a).backward()
        opt.step()
    assert attn.k_proj_weight.grad.abs().sum() > 0  # gradient reaches the branch's inputs


def test_chunks_sharing_a_perceptual_row_attend_to_it_as_if_each_had_its_own_copy():
    """R consecutive chunks per perceptual row (the training repeats, CFG's pair) query
    its tokens together: the output and the gradients are those of repeating the row."""
    expert = _expert()
    _randomise(expert)
    dit = expert.model
    x, tau = torch.randn(6, 4, 7), torch.tensor([5, 50, 99, 7, 20, 80])
    c, p = torch.randn(6, 16), torch.randn(2, 6, 8, requires_grad=True)
    shared = dit(x, tau, c, p)
    repeated = dit(x, tau, c, p.repeat_interleave(3, 0))
    torch.testing.assert_close(shared, repeated, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(shared[:3], dit(x[:3], tau[:3], c[:3], p[1:]))  # the row matters
    w = torch.randn_like(shared)
    g_shared = torch.autograd.grad((shared * w).sum(), [p, *dit.parameters()])
    g_repeated = torch.autograd.grad((repeated * w).sum(), [p, *dit.parameters()])
    for a, b in zip(g_shared, g_repeated, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="5 chunks for 2 perceptual rows"):
        dit(x[:5], tau[:5], c[:5], p)


def test_perception_from_projected_keys_is_multihead_attention_and_sampling_projects_them_once():
    """``DiT.perceptual_kv`` + the blocks' attention is ``nn.MultiheadAttention`` on the
    same weights (checkpoints load unchanged), packed or not; DDIM projects the keys
    and values once per chain, not once per step."""
    for width, perceptual_width in ((32, 8), (32, 32)):  # separate and packed in-projections
        torch.manual_seed(0)
        cfg = ActionConfig(width=width, depth=2, heads=4, chunk=4)
        expert = DiffusionActionExpert(cfg, 16, perceptual_width)
        _randomise(expert)
        block = expert.model.blocks[1]
        assert (block.perception_attn.in_proj_weight is None) == (width != perceptual_width)
        q, p = torch.randn(3, 8, width), torch.randn(3, 6, perceptual_width)
        reference = block.perception_attn(q, p, p, need_weights=False)[0]
        ours = block._perceive(q, block.perceptual_kv(p))
        torch.testing.assert_close(ours, reference, rtol=1e-5, atol=1e-6)
    steps, projections = [], []
    hook = block.register_forward_hook(lambda m, args, out: steps.append(1))
    project = block.perceptual_kv
    block.perceptual_kv = lambda perceptual: projections.append(1) or project(perceptual)
    expert.sample(p, torch.randn(3, 16), torch.Generator().manual_seed(0), steps=5)
    hook.remove()
    assert len(steps) == 5 and len(projections) == 1


def test_padded_chunk_steps_do_not_count():
    expert = _expert(cfg_dropout=0.0)
    p, c, a = torch.randn(2, 6, 8), torch.randn(2, 16), torch.zeros(2, 4, 7)
    pad = torch.tensor([[False, False, True, True]] * 2)
    torch.manual_seed(1)
    clean = expert.loss(p, c, a, pad)
    a2 = a.clone()
    a2[:, 2:] = 0.9  # changing padded targets changes nothing
    torch.manual_seed(1)
    torch.testing.assert_close(expert.loss(p, c, a2, pad), clean)


def test_sample_weights_scale_each_samples_share_of_the_loss():
    expert = _expert(cfg_dropout=0.0, repeat=1)
    p, c, a = torch.randn(3, 6, 8), torch.randn(3, 16), torch.rand(3, 4, 7)
    noise, tau = torch.randn(3, 1, 4, 7), torch.tensor([[5], [40], [90]])

    def loss(rows, weight=None):
        w = None if weight is None else torch.tensor(weight)
        return expert.loss(p[rows], c[rows], a[rows], None, noise[rows], tau[rows], w)

    # a zero weight drops a sample; weights 1, 3 count the second sample three times
    torch.testing.assert_close(loss([0, 1, 2], [1.0, 0.0, 1.0]), loss([0, 2]))
    torch.testing.assert_close(loss([0, 1], [1.0, 3.0]), loss([0, 1, 1, 1]))
    torch.testing.assert_close(loss([0, 1, 2], [2.0, 2.0, 2.0]), loss([0, 1, 2]))


def test_normalizer_maps_percentiles_to_unit_range():
    actions = torch.linspace(-3, 5, 1001)[:, None].repeat(1, 7)
    actions[:, 6] = 1.0  # a constant dimension
    norm = ActionNormalizer(7).fit(actions)
    torch.testing.assert_close(norm.low[0], torch.tensor(-3 + 0.08), atol=1e-3, rtol=0)
    x = torch.tensor([[1.0] * 7])
    torch.testing.assert_close(norm.unnormalize(norm.normalize(x)), x, atol=1e-5, rtol=0)
    assert norm.normalize(torch.full((1, 7), 100.0)).max() == 1.0


def test_ensemble_weights_chunks_by_agreement_with_the_newest():
    ex = ChunkExecutor(
        ExecutionConfig(mode="ensemble", ensemble_chunks=2, ensemble_alpha=0.1), chunk=3, action_dim=2
    )
    state = ex.empty((1,))
    first = torch.tensor([[[1.0, 0.5], [0.0, 1.0], [5.0, 5.0]]])
    a0, state = ex.step(state, first, torch.tensor([True]), torch.tensor([True]))
    assert a0.tolist() == [[1.0, 1.0]]  # the gripper (last dim) is binarised
    second = torch.tensor([[[1.0, -1.0], [9.0, 9.0], [9.0, 9.0]]])
    a1, state = ex.step(state, second, torch.tensor([False]), torch.tensor([True]))
    preds = torch.tensor([[1.0, -1.0], [0.0, 1.0]])  # newest's step 0, the older chunk's step 1
    w = torch.exp(0.1 * torch.nn.functional.cosine_similarity(preds, preds[:1], dim=-1))
    expected = (w[:, None] * preds).sum(0) / w.sum()
    assert abs(a1[0, 0] - expected[0]) < 1e-6 and a1[0, 1] == -1.0
    a2, _ = ex.step(state, second, torch.tensor([True]), torch.tensor([True]))  # reset: history gone
    assert a2[0, 0] == 1.0


def test_one_chunk_ensemble_acts_on_the_current_chunk_alone_and_two_carry_the_previous():
    now = torch.tensor([[[0.5, 1.0], [0.0, 1.0], [0.0, 1.0]]])
    actions = {}
    for k in (1, 2):
        ex = ChunkExecutor(ExecutionConfig(ensemble_chunks=k, binarize_gripper=False), chunk=3, action_dim=2)
        for before in (-1.0, 1.0):  # two pasts (say the ball under cup 0 or cup 2), the same frame now
            earlier = torch.tensor([[[before, 1.0], [before, 1.0], [before, 1.0]]])
            _, state = ex.step(ex.empty((1,)), earlier, torch.tensor([True]), torch.tensor([True]))
            actions[k, before] = ex.step(state, now, torch.tensor([False]), torch.tensor([True]))[0]
    assert torch.equal(actions[1, -1.0], now[:, 0]) and torch.equal(actions[1, 1.0], now[:, 0])
    assert actions[2, -1.0][0, 0] < 0.5 < actions[2, 1.0][0, 0]  # the past reaches the action


def test_a_small_alpha_averages_disagreeing_chunks_and_a_large_one_follows_the_newest():
    earlier = torch.tensor([[[-1.0, 0.0], [-1.0, 0.0], [-1.0, 0.0]]])  # planned towards one cup
    now = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]])  # and now towards another
    moves = {}
    for alpha in (0.1, 10.0):
        cfg = ExecutionConfig(ensemble_chunks=2, ensemble_alpha=alpha, binarize_gripper=False)
        ex = ChunkExecutor(cfg, chunk=3, action_dim=2)
        _, state = ex.step(ex.empty((1,)), earlier, torch.tensor([True]), torch.tensor([True]))
        moves[alpha] = ex.step(state, now, torch.tensor([False]), torch.tensor([True]))[0][0, 0].item()
    # weights e^.1 (the newest) and e^-.1 (cos -1): (e^.1 - e^-.1) / (e^.1 + e^-.1) = tanh(.1)
    assert moves[0.1] == pytest.approx(torch.tanh(torch.tensor(0.1)).item())
    assert moves[10.0] == pytest.approx(1.0, abs=1e-8)  # cos -1: weight e^-10 against e^10


def test_open_loop_runs_k_actions_then_asks_again():
    cfg = ExecutionConfig(mode="open_loop", open_loop_steps=2, binarize_gripper=False)
    ex = ChunkExecutor(cfg, chunk=4, action_dim=1)
    state = TensorDict({"queue": torch.zeros(1, 2, 1), "left": torch.zeros(1, 1, dtype=torch.long)}, [1])
    chunk = torch.tensor([[[1.0], [2.0], [3.0], [4.0]]])
    got = []
    for _ in range(4):
        need = ex.needs_chunk(state, torch.tensor([False]))
        a, state = ex.step(state, chunk + 10 * len(got), torch.tensor([False]), need)
        got.append((bool(need), a.item()))
    assert got == [(True, 1.0), (False, 2.0), (True, 21.0), (False, 22.0)]
    binary = ChunkExecutor(ExecutionConfig(mode="open_loop", open_loop_steps=2), chunk=4, action_dim=2)
    chunk = torch.tensor([[[0.3, -1.04], [0.2, 0.7], [0.0, 0.0], [0.0, 0.0]]])  # a gripper off the grid
    a, state = binary.step(binary.empty((1,)), chunk, torch.tensor([True]), torch.tensor([True]))
    a2, _ = binary.step(state, chunk, torch.tensor([False]), torch.tensor([False]))
    assert a.tolist() == [[pytest.approx(0.3), -1.0]] and a2.tolist() == [[pytest.approx(0.2), 1.0]]


def test_adaln_starts_as_the_token_network_and_then_reads_the_condition():
    from mvla_rl.action.dit import DiT

    torch.manual_seed(0)
    token = DiT(7, 4, 32, 2, 2, 16, 8)
    adaln = DiT(7, 4, 32, 2, 2, 16, 8, conditioning="adaln")
    missing, unexpected = adaln.load_state_dict(token.state_dict(), strict=False)
    assert unexpected == [] and all(".ada." in k for k in missing)
    for net in (token, adaln):
        torch.nn.init.normal_(net.out.weight, std=0.1)  # the zero output layer would hide everything
    adaln.out.load_state_dict(token.out.state_dict())
    x, tau = torch.randn(3, 4, 7), torch.tensor([5, 50, 90])
    c, p = torch.randn(3, 16), torch.randn(3, 6, 8)
    torch.testing.assert_close(adaln(x, tau, c, p), token(x, tau, c, p))  # zero-initialised modulation
    with torch.no_grad():
        for block in adaln.blocks:
            block.ada.weight.normal_(std=0.1)
    assert not torch.allclose(adaln(x, tau, c, p), token(x, tau, c, p))
    with pytest.raises(ValueError, match="unknown conditioning"):
        DiT(7, 4, 32, 2, 2, 16, 8, conditioning="film")


def test_sample_prediction_regresses_the_clean_chunk_and_ddim_returns_it():
    expert = _expert(prediction="sample", cfg_dropout=0.0, repeat=1, cfg_scale=1.0)
    _randomise(expert)
    p, c, a = torch.randn(2, 6, 8), torch.randn(2, 16), torch.rand(2, 4, 7) * 2 - 1
    noise, tau = torch.randn(2, 1, 4, 7), torch.tensor([[3], [70]])
    noisy = expert.train_scheduler.add_noise(a, noise[:, 0], tau[:, 0])
    expected = (expert.model(noisy, tau[:, 0], c, p) - a).pow(2).mean()
    torch.testing.assert_close(expert.loss(p, c, a, noise=noise, tau=tau), expected)
    target = torch.rand(2, 4, 7) * 1.6 - 0.8  # a DiT that always predicts this chunk ...
    expert.model.denoise = lambda noisy, tau, cognitive, kv: target
    sampled = expert.sample(p, c, torch.Generator().manual_seed(0))
    torch.testing.assert_close(sampled, target)  # ... is sampled
    with pytest.raises(TypeError, match="action.prediction='velocity' must be one of 'sample', 'epsilon'"):
        _expert(prediction="velocity")


def test_perceptual_position_tells_the_expert_where_each_token_sits(tmp_path):
    from mvla_rl import MemoryVLAPolicy
    from mvla_rl.action.dit import DiT, grid_position
    from tests.policy_utils import obs, tiny_policy

    torch.manual_seed(0)
    plain = DiT(7, 4, 32, 1, 2, 16, 16)
    torch.manual_seed(0)
    placed = DiT(7, 4, 32, 1, 2, 16, 16, grid=2)
    assert plain.grid_position is None and "grid_position" not in placed.state_dict()
    pos = grid_position(2, 16)
    assert pos.shape == (4, 16) and torch.unique(pos, dim=0).shape[0] == 4  # one code per cell
    same = torch.randn(1, 1, 16).expand(1, 8, 16)  # two views of 2 x 2 tokens, all alike
    (k_plain, _), (k_placed, _) = plain.perceptual_kv(same)[0], placed.perceptual_kv(same)[0]
    assert torch.unique(k_plain[0].transpose(0, 1).flatten(1), dim=0).shape[0] == 1  # alike to it
    keys = k_placed[0].transpose(0, 1).flatten(1)  # [N, heads * d]
    assert torch.unique(keys.round(decimals=5), dim=0).shape[0] == 4  # each cell apart, views alike
    torch.testing.assert_close(keys[:4], keys[4:])
    torch.testing.assert_close(
        placed.perceptual_kv(same)[0][0], plain.perceptual_kv(same + pos.repeat(2, 1))[0][0]
    )
    with pytest.raises(ValueError, match="not whole 4-token patch grids"):
        placed.perceptual_kv(torch.randn(1, 6, 16))
    with pytest.raises(ValueError, match="divisible by 4"):
        grid_position(2, 18)
    policy = tiny_policy(action={"perceptual_position": True})
    assert policy.expert.model.grid_position.shape == (16, 16)  # the encoder's 4 x 4 grid
    images = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    out = policy(obs(images, ["touch the red cube"] * 2, [True, True], policy))
    policy.save_pretrained(tmp_path / "p")
    loaded = MemoryVLAPolicy.from_pretrained(tmp_path / "p", seed=0).eval()
    policy.seed = 0
    a = policy(obs(images, ["touch the red cube"] * 2, [True, True], policy))
    b = loaded(obs(images, ["touch the red cube"] * 2, [True, True], loaded))
    torch.testing.assert_close(a["action"], b["action"])
    assert out["action"].shape == (2, 7)
