"""MemoryVLAPolicy as a TorchRL module: state in the TensorDict, isolation, checkpoints."""

from __future__ import annotations

import functools
import json

import pytest
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, ParallelEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import step_mdp
from torchrl.weight_update import SharedMemWeightSyncScheme

import envs
from mvla_rl import MemoryVLAPolicy
from mvla_rl.encoders.cognitive import CausalLM
from tests.policy_utils import obs, tiny_policy


def _images(seed: int, b: int = 2) -> torch.Tensor:
    return torch.randint(
        0, 256, (b, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(seed)
    )


def _run(policy, frames: list[torch.Tensor], texts: list[str]) -> list[torch.Tensor]:
    """Step the policy over frames with the state carried as a collector would."""
    b = frames[0].shape[0]
    td = obs(frames[0], texts, [True] * b)
    td.update(policy.initial_state((b,)))
    actions = []
    for i, frame in enumerate(frames):
        td.set(("observation", "image"), frame)
        td.set("is_init", torch.full((b, 1), i == 0))
        out = policy(td.clone())
        actions.append(out["action"])
        td.update(out["next"].select("memory", "execution", strict=False))
    return actions


def test_changing_one_envs_history_leaves_the_others_action_unchanged():
    policy = tiny_policy()
    texts = ["touch the cup", "press red"]
    a = [_images(0), _images(1), _images(2)]
    b = [img.clone() for img in a]
    b[0][1], b[1][1] = _images(7)[1], _images(8)[1]  # env 1 sees another past; env 0 the same
    ra, rb = _run(policy, a, texts), _run(policy, b, texts)
    torch.testing.assert_close(ra[-1][0], rb[-1][0])
    assert not torch.allclose(ra[-1][1], rb[-1][1])


def test_memory_changes_the_action_and_the_reactive_policy_ignores_the_past():
    texts = ["touch the cup"]
    past1, past2, now = _images(1, 1), _images(2, 1), _images(3, 1)
    mem = tiny_policy(with_memory=True)
    assert not torch.allclose(_run(mem, [past1, now], texts)[-1], _run(mem, [past2, now], texts)[-1])
    reactive = tiny_policy(with_memory=False, execution={"mode": "open_loop", "open_loop_steps": 1})
    torch.testing.assert_close(
        _run(reactive, [past1, now], texts)[-1], _run(reactive, [past2, now], texts)[-1]
    )


def test_no_hidden_state_same_input_same_output():
    policy = tiny_policy()
    td = obs(_images(0), ["a", "b"], [True, False])
    td.update(policy.initial_state((2,)))
    one, two = policy(td.clone()), policy(td.clone())
    torch.testing.assert_close(one["action"], two["action"])
    torch.testing.assert_close(one["next", "memory", "perceptual"], two["next", "memory", "perceptual"])


def _env(policy, max_steps=4):
    base = envs.make("ShellGameTouch", image_size=32)
    return TransformedEnv(base, Compose(StepCounter(max_steps=max_steps), *policy.env_transforms()))


def test_collector_carries_the_memory_and_restarts_it_at_each_reset():
    policy = tiny_policy()
    collector = Collector(
        _env(policy), policy, frames_per_batch=10, total_frames=10, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    steps = batch["memory", "step"].squeeze(-1).tolist()
    assert steps == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]
    assert batch["memory", "perceptual_valid"].sum(-1).tolist() == steps
    assert batch["next", "memory", "step"].squeeze(-1).tolist() == [s + 1 for s in steps]
    assert batch["execution", "valid"].sum(-1).tolist() == [0, 1, 2, 2, 0, 1, 2, 2, 0, 1]


def test_chunk_execution_sends_the_chunk_head_to_the_env_as_one_macro_action():
    policy = tiny_policy(execution={"mode": "chunk", "open_loop_steps": 3})
    env = TransformedEnv(envs.make("ShellGameTouch", image_size=32), Compose(*policy.env_transforms()))
    collector = Collector(
        env, policy, frames_per_batch=4, total_frames=4, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    chunk = batch["vla_action", "chunk"]
    assert batch["action"].shape == (4, 3, 7)
    torch.testing.assert_close(batch["action"][..., :6], chunk[:, :3, :6])
    assert set(batch["action"][..., 6].unique().tolist()) <= {-1.0, 1.0}  # the gripper, binarised
    step = envs.task_class("ShellGameTouch").layout().slices["step"]
    steps = batch["next", "privileged"][:, step].squeeze(-1).tolist()
    done = batch["next", "done"].squeeze(-1).tolist()
    assert steps[:3] == [3, 6, 9]  # 3 env steps a call ...
    assert steps[3] == 12 or (done[3] and 9 < steps[3] < 12)  # ... unless the episode ends inside one
    assert batch["memory", "step"].squeeze(-1).tolist() == [0, 1, 2, 3]  # one bank write a call
    assert "execution" not in batch.keys()  # nothing to carry between calls


def test_rollout_check_specs_and_step_mdp_keep_the_state():
    policy = tiny_policy()
    env = _env(policy, max_steps=20)
    td = env.rollout(3, policy)
    assert td["memory", "step"].squeeze(-1).tolist() == [0, 1, 2]
    nxt = step_mdp(td[-1])
    assert nxt["memory", "step"].item() == 3


def _make_env():
    return envs.make("ShellGameTouch", image_size=32)


def test_parallel_env_and_multisync_collector_carry_the_memory():
    policy = tiny_policy()
    env = TransformedEnv(
        ParallelEnv(2, _make_env, mp_start_method="spawn"), Compose(*policy.env_transforms())
    )
    try:
        td = env.rollout(3, policy)
        assert td["memory", "step"].squeeze(-1).tolist() == [[0, 1, 2], [0, 1, 2]]
    finally:
        env.close()

    make = functools.partial(_env, policy)  # picklable for the spawned workers
    collector = MultiSyncCollector(
        [make, make],
        policy,
        frames_per_batch=8,
        total_frames=8,
        auto_register_policy_transforms=False,
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
    )
    try:
        batch = next(iter(collector))
        steps = batch["memory", "step"].reshape(-1).tolist()
        assert sorted(set(steps)) == [0, 1, 2, 3]
    finally:
        collector.shutdown()


def test_save_and_load_give_the_same_policy_and_bad_checkpoints_are_clear_errors(tmp_path):
    policy = tiny_policy(cognition={"tokenizer": "bpe"})  # with its tokeniser file
    policy.normalizer.low.fill_(-2.0)
    path = policy.save_pretrained(tmp_path / "ckpt")
    loaded = MemoryVLAPolicy.from_pretrained(path, seed=0).eval()
    td = obs(_images(0), ["a", "b"], [True, True], policy)
    torch.testing.assert_close(policy(td.clone())["action"], loaded(td.clone())["action"])
    assert loaded.normalizer.low[0] == -2.0
    assert json.loads((path / "action_stats.json").read_text())["low"][0] == -2.0
    single = MemoryVLAPolicy.from_pretrained(
        path, config_overrides={"execution": {"ensemble_chunks": 1}}, seed=0
    ).eval()
    assert single.config.execution.ensemble_chunks == 1 and single.config.action == loaded.config.action
    assert single.state_spec()["execution", "chunks"].shape[-3] == 1  # K = 1: the state holds one chunk
    td.update(single.initial_state((2,)))  # its chunk history holds one chunk
    torch.testing.assert_close(single(td.clone())["action"], loaded(td.clone())["action"])

    meta = json.loads((path / "config.json").read_text())
    meta["config"]["action"]["width"] = 64
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "config.json").write_text(json.dumps(meta))
    (tmp_path / "bad" / "model.safetensors").write_bytes((path / "model.safetensors").read_bytes())
    with pytest.raises(FileNotFoundError, match="tokenizer.json .its LM's tokeniser. is missing"):
        MemoryVLAPolicy.from_pretrained(tmp_path / "bad")
    (tmp_path / "bad" / "tokenizer.json").write_text((path / "tokenizer.json").read_text())
    with pytest.raises(ValueError, match="does not match its config"):
        MemoryVLAPolicy.from_pretrained(tmp_path / "bad")
    data = (path / "model.safetensors").read_bytes()
    (path / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupt"):
        MemoryVLAPolicy.from_pretrained(path)
    with pytest.raises(FileNotFoundError, match="not a policy checkpoint"):
        MemoryVLAPolicy.from_pretrained(tmp_path / "nothing")


def test_bad_inputs_are_clear_errors():
    policy = tiny_policy()
    good = obs(_images(0), ["a", "b"], [True, True], policy)
    with pytest.raises(
        ValueError, match=r"image \('observation', 'image'\) must have shape \(2, 3, 32, 32\)"
    ):
        policy(obs(torch.zeros(2, 3, 64, 64, dtype=torch.uint8), ["a", "b"], [True, True], policy))
    with pytest.raises(TypeError, match="must be uint8"):
        policy(obs(torch.zeros(2, 3, 32, 32), ["a", "b"], [True, True], policy))
    with pytest.raises(KeyError, match="language_instruction"):
        policy(good.exclude("language_instruction"))
    wrong = good.clone()
    wrong.update(tiny_policy(memory={"length": 8}).initial_state((2,)))  # a bank of another length
    with pytest.raises(ValueError, match="memory state 'perceptual' has shape"):
        policy(wrong)


def test_robot_state_conditions_the_action_and_is_checked():
    policy = tiny_policy(proprio={"enabled": True})
    policy.state_normalizer.low.fill_(-1.0)
    policy.state_normalizer.high.fill_(1.0)
    td = obs(_images(0), ["a", "a"], [True, True], policy)
    td.set(("observation", "state"), torch.zeros(2, 10))
    base = policy(td.clone())["vla_action", "chunk"]
    moved = td.clone()
    moved["observation", "state"][1] = 0.5  # only env 1's state changes
    out = policy(moved)["vla_action", "chunk"]
    torch.testing.assert_close(out[0], base[0])
    assert (out[1] - base[1]).abs().max() > 1e-3
    with pytest.raises(KeyError, match=r"no robot state at \('observation', 'state'\)"):
        policy(td.exclude(("observation", "state")))
    td.set(("observation", "state"), torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"must have shape \(2, 10\), got \(2, 4\)"):
        policy(td)
    assert "robot-state MLP" in policy.num_parameters()


def test_two_cameras_give_twice_the_perceptual_tokens_and_run_in_the_env():
    policy = tiny_policy(vision={"cameras": ("image", "wrist_image")})
    single = tiny_policy()
    env = TransformedEnv(
        envs.make("PickPlace", image_size=32, wrist_camera=True), Compose(*policy.env_transforms())
    )
    td = env.reset()
    p, _ = policy.encode(td.unsqueeze(0))
    p1, _ = single.encode(td.unsqueeze(0))
    assert p.shape[1] == 2 * p1.shape[1]
    traj = env.rollout(2, policy)
    assert traj["memory", "perceptual"].shape[-2] == 2 * p1.shape[1]


def test_non_finite_memory_is_a_clear_error():
    policy = tiny_policy()
    td = obs(_images(0), ["a", "b"], [False, False])
    td.update(policy.initial_state((2,)))
    td["memory", "cognitive"][1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="memory state 'cognitive' has non-finite values"):
        policy(td)


def test_lstm_baseline_sequence_mode_equals_step_mode_with_resets_and_carried_state():
    from torchrl.modules import set_recurrent_mode

    policy = tiny_policy(False, recurrent={"enabled": True, "hidden": 8})
    b, t = 2, 6
    torch.manual_seed(1)
    p, c = torch.randn(b, t, 3, 16), torch.randn(b, t, 32)
    is_init = torch.zeros(b, t, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 3] = True  # env 1 resets mid-sequence
    with torch.no_grad():
        state, steps = policy._lstm_empty((b,), "cpu"), []
        for i in range(t):
            ci, state = policy._recurrent(p[:, i], c[:, i], is_init[:, i], state)
            steps.append(ci)
        steps = torch.stack(steps, 1)
        with set_recurrent_mode(True):
            seq, _ = policy._recurrent(p, c, is_init, policy._lstm_empty((b, t), "cpu"))
    torch.testing.assert_close(seq, steps)
    with torch.no_grad():  # the reset forgets: env 1 at t = 3 acts as from an empty state
        fresh, _ = policy._recurrent(p[1:, 3], c[1:, 3], is_init[1:, 3], policy._lstm_empty((1,), "cpu"))
        carried, _ = policy._recurrent(p[1:, 3], c[1:, 3], torch.zeros(1, 1, dtype=torch.bool), state[1:])
    torch.testing.assert_close(steps[1:, 3], fresh)
    assert not torch.allclose(carried, fresh)  # and without the reset the state matters


def test_cognitive_token_does_not_depend_on_the_other_prompts_in_the_batch():
    """Rows are padded to the longest prompt of the batch; the causal LM's EOS state of a
    short prompt is the same alone and beside a long one."""
    policy = tiny_policy()
    images = _images(0)
    short = "touch it"
    _, alone = policy.encode(obs(images[:1], [short], [True]))
    _, mixed = policy.encode(obs(images, [short, "touch the cup that hides the ball, then wait"], [True] * 2))
    torch.testing.assert_close(mixed[:1], alone, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("depth", [1, 3])
def test_the_lm_read_at_the_eos_positions_equals_the_full_pass_there_with_its_gradients(depth):
    """``CausalLM(embeds, at)`` runs the last block at ``at`` only: its values and every
    gradient are the full pass's at those positions (rows of different lengths)."""
    torch.manual_seed(0)
    lm = CausalLM(vocab=259, width=32, depth=depth, heads=4, max_len=40)
    for p in lm.parameters():  # away from the initialisation, so every branch matters
        p.data += 0.1 * torch.randn_like(p)
    embeds = torch.randn(4, 30, 32, requires_grad=True)
    at = torch.tensor([29, 3, 17, 0])
    fast = lm(embeds, at)
    full = lm(embeds)[torch.arange(4), at]
    torch.testing.assert_close(fast, full, rtol=1e-5, atol=1e-5)
    weights, inputs = torch.randn_like(full), [embeds, lm.pos, *lm.blocks.parameters(), *lm.norm.parameters()]
    grads = torch.autograd.grad((fast * weights).sum(), inputs)
    ref = torch.autograd.grad((full * weights).sum(), inputs)
    for g, r in zip(grads, ref, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)
    assert grads[0][1, 4:].abs().max() == 0  # causal: nothing after row 1's position reaches it


def test_a_frame_stack_reads_every_frames_perceptual_tokens_and_the_newest_frames_cognition():
    """With vision.history = k the LM runs on the newest frame of each row only (the
    cognitive token is that frame's), the perceptual tokens come from all k frames."""
    k = 3
    policy = tiny_policy(with_memory=False, vision={"history": k})
    frames = _images(1, b=2 * k)  # two rows of k frames, oldest first
    texts = ["touch the red cup", "touch it"]
    stacked = frames.view(2, k * 3, 32, 32)
    p, c = policy.encode(obs(stacked, texts, [True] * 2))
    p_frames, _ = policy.encoder([frames], [t for t in texts for _ in range(k)])
    _, c_newest = policy.encoder([frames.view(2, k, 3, 32, 32)[:, -1]], texts)
    torch.testing.assert_close(c, c_newest, rtol=1e-5, atol=1e-5)
    expected = (p_frames.view(2, k, *p_frames.shape[1:]) + policy.frame_embedding).flatten(1, 2)
    torch.testing.assert_close(p, expected, rtol=1e-5, atol=1e-5)
    assert p.shape[1] == k * policy.encoder.tokens_per_view
    older = stacked.clone()
    older[:, :3] = 255 - older[:, :3]  # change the oldest frame only: c stays, p moves
    p2, c2 = policy.encode(obs(older, texts, [True] * 2))
    torch.testing.assert_close(c2, c, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(p2, p)


def test_a_frame_stack_encodes_each_distinct_frame_once_with_the_same_tokens_and_gradients():
    """Sliding-window rows (row t holds frames t-k+1..t, as in training) share frames: the
    towers run on the distinct ones only, and p, c and the gradients equal those of
    encoding every frame."""
    k = 4
    policy = tiny_policy(with_memory=False, vision={"history": k})
    episode = _images(2, b=6)  # six frames of one episode
    rows = torch.arange(6)[:, None] + torch.arange(-k + 1, 1)
    frames = episode[rows.clamp(min=0)].flatten(0, 1)  # [6 * k, 3, H, W], the first frame repeated
    texts = ["touch the red cup"] * 6
    seen = []
    hook = policy.encoder.dino.register_forward_hook(lambda m, i, o: seen.append(i[0].shape[0]))
    p, c = policy.encoder([frames], texts, frames=k)
    hook.remove()
    assert seen == [6]
    p_every, _ = policy.encoder([frames], [t for t in texts for _ in range(k)])
    _, c_newest = policy.encoder([episode], texts)
    torch.testing.assert_close(p, p_every, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(c, c_newest, rtol=1e-5, atol=1e-5)
    weights = torch.randn_like(p)
    grad = torch.autograd.grad((p * weights).sum(), policy.encoder.dino.parameters())
    grad_every = torch.autograd.grad((p_every * weights).sum(), policy.encoder.dino.parameters())
    for a, b in zip(grad, grad_every, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_training_conditions_the_dit_on_the_tokens_a_rollout_computes():
    """The loss (sequence mode over a [B, T] window) and the rollout (step mode, the state
    carried) give the DiT the same tokens at every frame, with memory, imagination and the
    LSTM all on: one order of the stages in both."""
    from tensordict import NonTensorStack, TensorDict

    policy = tiny_policy(
        True,
        recurrent={"enabled": True, "hidden": 8},
        imagination={
            "enabled": True,
            "world_model": {"horizon": 2, "vae_channels": (8, 16, 16), "unet_channels": (32, 32)},
            "tokens": 4,
            "queries": 2,
            "heads": 2,
        },
        execution={"compiled": "eager", "ensemble_chunks": 1},
    )
    policy.config.imagination.world_model.past_frames = 0  # (the loss then reads each frame alone)
    policy = type(policy)(policy.config, seed=0).eval()
    torch.manual_seed(0)
    for p in policy.parameters():
        p.data += 0.05 * torch.randn_like(p)
    b, t, texts = 2, 4, ["touch the cup", "find the ball"]
    images = torch.randint(
        0, 256, (b, t, 3, 32, 32), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    seen: dict[str, list] = {"step": [], "loss": []}
    sample, loss = policy.expert.sample, policy.expert.loss
    policy.expert.sample = lambda p, c, *a, **k: seen["step"].append((p, c)) or sample(p, c, *a, **k)
    policy.expert.loss = lambda p, c, *a, **k: seen["loss"].append((p, c)) or loss(p, c, *a, **k)
    with torch.no_grad():
        state = policy.initial_state((b,))
        for i in range(t):
            td = obs(images[:, i], texts, [i == 0] * b)
            td.update(state)
            state = policy(td)["next"].select(*state.keys())
        batch = TensorDict(
            {
                "observation": {"image": images},
                "is_init": (torch.arange(t) == 0).expand(b, t)[..., None].clone(),
                "vla_action": {"chunk": torch.zeros(b, t, policy.config.action.chunk, 7)},
            },
            batch_size=[b, t],
        )
        batch.set("language_instruction", NonTensorStack.from_list([[x] * t for x in texts]))
        policy.loss(batch)
    ((p_seq, c_seq),) = seen["loss"]
    p_step = torch.stack([p for p, _ in seen["step"]], 1).flatten(0, 1)  # [B, T] order, as the loss's
    c_step = torch.stack([c for _, c in seen["step"]], 1).flatten(0, 1)
    torch.testing.assert_close(p_seq, p_step, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(c_seq, c_step, rtol=1e-4, atol=1e-4)
