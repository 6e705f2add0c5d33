"""The imitation trainer: exact resume, frame stacks consistent between training and
rollouts, augmentation on uint8 frames."""

from __future__ import annotations

from unittest import mock

import pytest
import torch
from safetensors.torch import load_file
from tensordict import NonTensorStack, TensorDict
from torchrl.envs import Compose, TransformedEnv

import envs
from mvla_rl import MemoryVLAPolicy
from mvla_rl.action import ActionNormalizer
from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from mvla_rl.data.sampling import decision_frames, history_indices, keyframe_weights
from mvla_rl.training.augment import AugmentConfig, FrameAugmentation
from mvla_rl.training.imitation import (
    BatchBuilder,
    FrameTable,
    TrainConfig,
    compile_for_training,
    lr_lambda,
    policy_config,
    policy_for,
    policy_inputs,
    train,
)
from tests.policy_utils import tiny_config, tiny_policy

TINY = {
    k: v
    for k, v in tiny_config(True).to_dict().items()
    if k in ("vision", "perception", "cognition", "action")
}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "shell"
    return str(
        collect_demos(
            DemoConfig(tasks=["ShellGameTouch"], episodes=4, image_size=32, out_dir=str(out)), False
        )
    )


def _cfg(demos, out, **kw) -> TrainConfig:
    base = dict(
        datasets=[demos],
        policy="memoryvla",
        overrides={**TINY, "memory": {"length": 4, "heads": 2}},
        sampler="stream",
        batch=2,
        window=3,
        steps=4,
        warmup=2,
        checkpoint_every=100,
        out_dir=str(out),
        progress=False,
    )
    base.update(kw)
    return TrainConfig(**base)


def test_keyframe_weights_reach_the_loss(demos, tmp_path):
    table = FrameTable([demos])
    config = policy_config("reactive", TINY)
    build = BatchBuilder(table, config, None, keyframe_weight=2.0)
    weights = keyframe_weights(table.action, table.episode, 2.0)
    first = int((weights != weights[0]).nonzero()[0])  # six frames with a keyframe among them
    idx, is_init = (
        torch.arange(max(first - 3, 0), max(first - 3, 0) + 6)[None],
        torch.zeros(1, 6, dtype=torch.bool),
    )
    batch = build(idx, is_init)
    assert batch["loss_weight"].unique().numel() > 1
    torch.testing.assert_close(batch["loss_weight"], weights[idx])
    assert "loss_weight" not in BatchBuilder(table, config, None)(idx, is_init).keys()
    policy = policy_for(table, "reactive", TINY)
    torch.manual_seed(0)
    weighted, _ = policy.loss(batch)
    batch["loss_weight"] = torch.ones(1, 6)
    torch.manual_seed(0)
    uniform, _ = policy.loss(batch)
    torch.manual_seed(0)
    assert torch.allclose(uniform, policy.loss(batch.exclude("loss_weight"))[0])
    assert not torch.allclose(weighted, uniform)


def test_compile_takes_the_modules_the_loss_calls_the_dit_among_them():
    """The action expert has no forward of its own: compiling it would compile nothing."""
    policy = tiny_policy(with_memory=True).train()
    with mock.patch.object(torch.nn.Module, "compile", autospec=True) as compile_:
        modules = compile_for_training(policy)
    assert [call.args[0] for call in compile_.call_args_list] == modules
    assert any(m is policy.expert.model for m in modules) and not any(m is policy.expert for m in modules)
    called = []
    for m in modules:
        m.register_forward_hook(lambda module, *_: called.append(module))
    batch = TensorDict(
        {
            "observation": {"image": torch.randint(0, 256, (2, 2, 3, 32, 32), dtype=torch.uint8)},
            ("vla_action", "chunk"): torch.rand(2, 2, 4, 7),
        },
        batch_size=[2, 2],
    )
    batch.set("language_instruction", NonTensorStack.from_list([["touch the cup"] * 2] * 2))
    policy.loss(batch)[0].backward()
    assert all(any(c is m for c in called) for m in modules)


def test_resume_continues_exactly(demos, tmp_path):
    straight = train(_cfg(demos, tmp_path / "a"))
    assert straight["steps"] == 4
    first = train(_cfg(demos, tmp_path / "b", max_minutes=1e-9))  # "crashes" after one step
    assert first["steps"] == 1
    resumed = train(_cfg(demos, tmp_path / "b"))
    assert resumed["steps"] == 4
    a, b = (
        load_file(tmp_path / "a/final/model.safetensors"),
        load_file(tmp_path / "b/final/model.safetensors"),
    )
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    with pytest.raises(ValueError, match=r"other settings \(batch, lr\)"):
        train(_cfg(demos, tmp_path / "b", batch=3, lr=1e-3, steps=6))  # not a continuation of b
    assert train(_cfg(demos, tmp_path / "b", steps=5, progress=True))["steps"] == 5  # longer: resumes
    # the trained policy loads and differs from a fresh one (training did something)
    policy = MemoryVLAPolicy.from_pretrained(tmp_path / "a/final")
    fresh = MemoryVLAPolicy(policy.config)
    assert not torch.equal(policy.expert.model.out.weight, fresh.expert.model.out.weight)  # zero at init
    fitted = ActionNormalizer(7).fit(DemoDataset(demos).frames["action"])  # saved with the weights
    torch.testing.assert_close(policy.normalizer.low, fitted.low)
    torch.testing.assert_close(policy.normalizer.high, fitted.high)
    states = ActionNormalizer(10).fit(DemoDataset(demos).frames["observation", "state"])  # proprio on
    torch.testing.assert_close(policy.state_normalizer.low, states.low)
    torch.testing.assert_close(policy.state_normalizer.high, states.high)


def test_the_gripper_is_binarised_only_when_the_demos_gripper_is_binary(demos):
    table = FrameTable([str(demos)])
    assert policy_for(table, "reactive", TINY).config.execution.binarize_gripper
    table.action[:, -1] = torch.linspace(-0.7, 0.7, len(table))  # a continuous last dim (a torque)
    assert not policy_for(table, "reactive", TINY).config.execution.binarize_gripper


def test_unknown_sampler_and_preset_are_errors(demos, tmp_path):
    with pytest.raises(ValueError, match="sampler"):
        train(_cfg(demos, tmp_path, sampler="random"))
    with pytest.raises(ValueError, match="preset"):
        policy_config("transformer_xl")


def test_learning_rate_warms_up_linearly_then_follows_its_schedule():
    cosine = lr_lambda(TrainConfig(steps=110, warmup=10))
    constant = lr_lambda(TrainConfig(steps=110, warmup=10, schedule="constant"))
    for factor in (cosine, constant):
        assert [factor(s) for s in (0, 4, 9)] == pytest.approx([0.1, 0.5, 1.0])
    assert [cosine(s) for s in (10, 60, 110, 200)] == pytest.approx([1.0, 0.5, 0.0, 0.0], abs=1e-12)
    assert [constant(s) for s in (10, 60, 110, 200)] == [1.0] * 4
    with pytest.raises(ValueError, match="schedule 'linear'"):
        lr_lambda(TrainConfig(schedule="linear"))


def test_frame_stacks_in_training_match_catframes_in_rollouts():
    cfg = policy_config("framestack4", {**TINY, "vision": {**TINY["vision"], "image_size": 32}})
    policy = MemoryVLAPolicy(cfg)
    env = TransformedEnv(
        envs.make("ShellGameTouch", image_size=32, seed=3), Compose(*policy.env_transforms())
    )
    traj = env.rollout(8, envs.make_expert("ShellGameTouch"), break_when_any_done=False, auto_reset=True)
    stacks = traj["observation", "image"]  # [T, 12, H, W], oldest frame first
    newest = stacks[:, -3:]
    episode = torch.cumsum(traj["is_init"].squeeze(-1).long(), 0)
    rebuilt = newest[history_indices(episode, 4)].flatten(1, 2)  # what the trainer builds from a dataset
    assert torch.equal(rebuilt, stacks)
    assert not torch.equal(stacks[5, :3], stacks[5, -3:])  # the stack really holds older frames


def test_clip_augmentation_draws_once_per_row_and_frame_augmentation_per_frame():
    frame = torch.randint(0, 256, (1, 1, 3, 32, 32), dtype=torch.uint8)
    images = frame.expand(3, 4, 3, 32, 32).clone()  # 3 rows of 4 identical frames
    torch.manual_seed(0)
    clip = FrameAugmentation(AugmentConfig(enabled=True, per="clip"), 32)(images)
    assert all(torch.equal(clip[b, t], clip[b, 0]) for b in range(3) for t in range(4))
    assert not torch.equal(clip[0, 0], clip[1, 0]) and not torch.equal(clip[0, 0], images[0, 0])
    per_frame = FrameAugmentation(AugmentConfig(enabled=True), 32)(images)  # per frame, the default
    assert not torch.equal(per_frame[0, 0], per_frame[0, 1])
    with pytest.raises(ValueError, match="per="):
        FrameAugmentation(AugmentConfig(enabled=True, per="row"), 32)


def test_augmentation_keeps_uint8_frames_and_is_off_when_disabled():
    images = torch.randint(0, 256, (2, 5, 6, 32, 32), dtype=torch.uint8)  # [B, T, 3k=6, H, W]
    assert FrameAugmentation(AugmentConfig(enabled=False), 32)(images) is images
    torch.manual_seed(0)
    out = FrameAugmentation(AugmentConfig(enabled=True), 32)(images)
    assert out.dtype == torch.uint8 and out.shape == images.shape
    assert not torch.equal(out, images)
    grey = torch.full((4, 3, 32, 32), 128, dtype=torch.uint8)  # crop and colour ops keep a grey frame uniform
    g = FrameAugmentation(AugmentConfig(enabled=True, hue=0.0, saturation=0.0), 32)(grey).float()
    assert (g.amax((1, 2, 3)) - g.amin((1, 2, 3))).max() <= 1
    assert (g.mean((1, 2, 3)) - 128).abs().max() <= (
        (128 / 255 + 0.2) * 1.2 - 128 / 255
    ) * 255 + 1  # brightness, then contrast
    with pytest.raises(ValueError, match="uint8"):
        FrameAugmentation(AugmentConfig(enabled=True), 32)(images.float())


def test_decision_weights_and_high_noise_timesteps_reach_the_batch(demos):
    table = FrameTable([demos])
    config = policy_config("reactive", TINY)
    decision = decision_frames(table.action, table.episode)
    assert decision.any()
    idx = torch.arange(table.episode.shape[0])[None]
    is_init = torch.zeros_like(idx, dtype=torch.bool)
    batch = BatchBuilder(table, config, None, decision_weight=5.0)(idx, is_init)
    torch.testing.assert_close(batch["loss_weight"][0], torch.where(decision, 5.0, 1.0))
    both = BatchBuilder(table, config, None, keyframe_weight=2.0, decision_weight=5.0)(idx, is_init)
    key = keyframe_weights(table.action, table.episode, 2.0)
    torch.testing.assert_close(both["loss_weight"][0], torch.where(decision, 5.0 * key, key))
    assert ("vla_action", "tau") not in batch.keys(True)
    torch.manual_seed(0)
    build = BatchBuilder(table, config, None, noise_bias="decisions")
    taus = torch.stack([build.timesteps(idx) for _ in range(200)])  # [200, 1, N, repeat]
    steps = config.action.train_steps
    assert taus.shape[-1] == config.action.repeat and int(taus.max()) < steps and int(taus.min()) >= 0
    at_decisions, elsewhere = taus[:, 0, decision].float().mean(), taus[:, 0, ~decision].float().mean()
    assert abs(float(elsewhere) / steps - 0.495) < 0.03  # uniform
    assert abs(float(at_decisions) / steps - 0.6) < 0.05  # Beta(1.5, 1): mean 0.6
    assert ("vla_action", "tau") in build(idx, is_init).keys(True)
    everywhere = BatchBuilder(table, config, None, noise_bias="all").timesteps(idx).float().mean() / steps
    assert abs(float(everywhere) - 0.6) < 0.05
    with pytest.raises(ValueError, match="unknown noise_bias 'low'"):
        BatchBuilder(table, config, None, noise_bias="low")


def test_foresight_targets_are_the_next_decisions_chunk_and_padded_after_it(demos):
    table = FrameTable([demos])
    idx = torch.arange(table.episode.shape[0])[None]
    is_init = torch.zeros_like(idx, dtype=torch.bool)
    plain = BatchBuilder(table, policy_config("memoryvla", TINY), None)(idx, is_init)
    assert ("vla_action", "foresight") not in plain.keys(True)
    config = policy_config("memoryvla", {**TINY, "action": {**TINY["action"], "foresight_weight": 1.0}})
    batch = BatchBuilder(table, config, None)(idx, is_init)
    decision = torch.nonzero(decision_frames(table.action, table.episode)).squeeze(-1)
    assert len(decision) > 1
    ahead, pad = batch["vla_action", "foresight"][0], batch["vla_action", "foresight_is_pad"][0]
    chunk = batch["vla_action", "chunk"][0]
    for d in decision.tolist():
        start = int(torch.nonzero(table.episode == table.episode[d])[0])
        assert start < d
        for frame in (start, d - 1):  # frames before the decision: its chunk, its padding
            torch.testing.assert_close(ahead[frame], chunk[d])
            assert torch.equal(pad[frame], batch["action_is_pad"][0, d])
        assert pad[d].all() and pad[d + 1].all()  # at and after the decision: no target
    assert ("vla_action", "foresight_at") not in batch.keys(True)


def test_foresight_context_points_at_the_next_decision_in_the_window(demos):
    table = FrameTable([demos])
    n = table.episode.shape[0]
    action = {**TINY["action"], "foresight_weight": 1.0, "foresight_context": "mean"}
    build = BatchBuilder(table, policy_config("memoryvla", {**TINY, "action": action}), None)
    decision = torch.nonzero(decision_frames(table.action, table.episode)).squeeze(-1)
    d = int(decision[0])
    start = int(torch.nonzero(table.episode == table.episode[d])[0])
    whole = torch.arange(start, min(d + 3, n))[None]  # the episode's start to past its decision
    at = build(whole, torch.zeros_like(whole, dtype=torch.bool))["vla_action", "foresight_at"][0]
    assert at[: d - start].eq(d - start).all()  # every frame before it: the decision's position
    assert at[d - start :].eq(-1).all()  # at and after it: none ahead
    cut = torch.arange(start, d)[None]  # a window that stops before its decision
    at = build(cut, torch.zeros_like(cut, dtype=torch.bool))["vla_action", "foresight_at"][0]
    assert at.eq(-1).all()
    with pytest.raises(ValueError, match="foresight_context=mean is read by the foresight head"):
        policy_config("memoryvla", {**TINY, "action": {**TINY["action"], "foresight_context": "mean"}})


def test_decision_switches_are_checked_and_train(demos, tmp_path):
    with pytest.raises(ValueError, match="decision_windows=true samples groups: use sampler=group"):
        _cfg(demos, tmp_path, decision_windows=True, sampler="stream")
    with pytest.raises(ValueError, match="decision_weight=-1.0 must be >= 0"):
        _cfg(demos, tmp_path, decision_weight=-1.0)
    cfg = _cfg(
        demos, tmp_path, sampler="group", decision_windows=True, decision_weight=3.0, noise_bias="decisions"
    )
    summary = train(cfg)
    assert summary["steps"] == cfg.steps


def test_the_memory_probe_measures_known_values_on_a_hand_made_policy(demos):
    """A policy whose every chunk is the demos' action at the decision frames (an oracle)
    has zero decision error; one that always answers zeros has the error of zeros."""
    from mvla_rl.training.memory_probe import MemoryProbe, emerged, held_out_episodes

    table = FrameTable([demos])
    policy = policy_for(table, "memoryvla", {**TINY, "memory": {"length": 4, "heads": 2}})
    build = BatchBuilder(table, policy.config, None)
    ids = held_out_episodes(table.action, table.episode, 2)
    probe = MemoryProbe(build, ids)
    assert len(probe.decision) == 2
    rows = probe(policy)
    assert set(rows) >= {"decision_error", "guess_error", "attention_first/perceptual", "gate/cognitive"}
    true = table.action[probe.decision, 0]
    assert abs(rows["guess_error"] - float((true - true.median()).abs().mean())) < 1e-6
    assert 0.0 <= rows["attention_first/perceptual"] <= 1.0 + 1e-6
    assert 0.0 <= rows["attention_entropy/perceptual"] <= 1.0 + 1e-6
    assert 0.0 < rows["gate/perceptual"] < 1.0
    assert abs(rows["gate/perceptual"] - 0.5) < 0.05  # the gate starts half open (bias 0)

    def answer(chunk_of):
        def forward(td):
            out = original(td)
            out.set(("vla_action", "chunk"), chunk_of(out))
            return out

        return forward

    original = policy.forward
    decision_action = table.action[probe.decision]  # in probe order: one row per replayed episode
    policy.forward = answer(
        lambda out: decision_action[:, None].expand_as(out["vla_action", "chunk"]).clone()
    )
    assert probe(policy)["decision_error"] < 1e-6
    policy.forward = answer(lambda out: torch.zeros_like(out["vla_action", "chunk"]))
    assert abs(probe(policy)["decision_error"] - float(true.abs().mean())) < 1e-6
    steps = [
        {"step": 10, "decision_error": 0.9, "guess_error": 1.0},
        {"step": 20, "decision_error": 0.3, "guess_error": 1.0},
    ]
    assert emerged(steps, 0.5) == 20 and emerged(steps, 0.2) is None
    with pytest.raises(ValueError, match="probe_episodes=99, but only"):
        held_out_episodes(table.action, table.episode, 99)
    assert "aux_decision_error" not in rows
    # the auxiliary head's read-out: a head that answers the normalised 0 answers the
    # middle of the demos' action range
    aux = policy_for(table, "memoryvla", {**TINY, "action": {**TINY["action"], "aux_weight": 1.0}})
    torch.nn.init.zeros_(aux.aux_head[-1].weight)
    torch.nn.init.zeros_(aux.aux_head[-1].bias)
    middle = (aux.normalizer.low[0] + aux.normalizer.high[0]) / 2
    rows = MemoryProbe(BatchBuilder(table, aux.config, None), ids)(aux)
    assert abs(rows["aux_decision_error"] - float((true - middle).abs().mean())) < 1e-5
    assert "foresight_error_first" not in rows
    # the foresight head's, at the cue's frame and at the frame before the decision: a head
    # that answers the normalised 0 answers the middle of the range at both, for every episode
    ahead = policy_for(table, "memoryvla", {**TINY, "action": {**TINY["action"], "foresight_weight": 1.0}})
    torch.nn.init.zeros_(ahead.foresight_head[-1].weight)
    torch.nn.init.zeros_(ahead.foresight_head[-1].bias)
    rows = MemoryProbe(BatchBuilder(table, ahead.config, None), ids)(ahead)
    for name in ("first", "last"):
        assert abs(rows[f"foresight_error_{name}"] - float((true - middle).abs().mean())) < 1e-5
    # with a context, the head reads the decision frame's encoder tokens at every frame: a
    # head that reads only the context answers the same at the cue's frame and before it
    action = {**TINY["action"], "foresight_weight": 1.0, "foresight_context": "mean"}
    ctx = policy_for(table, "memoryvla", {**TINY, "action": action}).eval()
    build = BatchBuilder(table, ctx.config, None)
    probe = MemoryProbe(build, ids)
    first = ctx.foresight_head[0]
    with torch.no_grad():
        frames = probe.decision[:, None]
        decision = policy_inputs(build(frames, torch.ones_like(frames, dtype=torch.bool))[:, 0])
        enc = ctx._encode(*ctx.inputs(decision))[0].mean(1)  # [n, d_p]
        first.weight[:, : -enc.shape[-1]] = 0.0  # the head reads only the context
        rows = probe(ctx)
        seen = torch.cat([torch.zeros(len(enc), first.in_features - enc.shape[-1]), enc], -1)
        chunk = ctx.foresight_head(seen).view(len(enc), ctx.config.action.chunk, -1)
        direct = ctx.normalizer.unnormalize(chunk)[:, 0, 0]
    expected = float((direct - true).abs().mean())
    for name in ("first", "last"):
        assert abs(rows[f"foresight_error_{name}"] - expected) < 1e-5


def test_training_with_the_probe_holds_its_episodes_out_and_writes_probes_json(demos, tmp_path):
    import json

    cfg = _cfg(demos, tmp_path, sampler="group", probe_every=2, probe_episodes=1, steps=4)
    summary = train(cfg)
    written = json.loads((tmp_path / "probes.json").read_text())
    assert [r["step"] for r in written["rows"]] == [2, 4]
    assert "memory_emerged_step" in summary
    scalars = tmp_path / "imitation" / "scalars"  # the CSV logger: a directory per "/" prefix
    for name in (
        "probe/decision_error",
        "probe/attention_first/perceptual",
        "grad_norm/retrieval_perceptual",
    ):
        assert (scalars / f"{name}.csv").exists(), name


def test_the_probe_plot_reads_probes_json_and_names_the_emergence(tmp_path):
    import json

    from tools.plot_probes import plot

    run = tmp_path / "run"
    run.mkdir()
    rows = [
        {
            "step": s,
            "decision_error": e,
            "guess_error": 1.0,
            "attention_first/perceptual": a,
            "gate/perceptual": 0.5,
        }
        for s, e, a in [(100, 0.9, 0.1), (200, 0.4, 0.5)]
    ]
    (run / "probes.json").write_text(json.dumps({"rows": rows, "emerged_step": 200}))
    lines = plot([run], tmp_path / "p.png")
    assert lines == [f"{run}: memory emerged at step 200"] and (tmp_path / "p.png").stat().st_size > 0
    with pytest.raises(FileNotFoundError, match="train with probe_every=N"):
        plot([tmp_path], tmp_path / "q.png")


@pytest.mark.parametrize("eval_every, validated_at", [(0, [4]), (2, [2, 4])])
def test_validation_runs_every_eval_every_steps_and_at_the_end(demos, tmp_path, eval_every, validated_at):
    cfg = _cfg(demos, tmp_path, steps=4, eval_every=eval_every, eval_episodes=1, eval_envs=1)
    summary = train(cfg)
    assert summary["best_val_success"] is not None
    rows = (tmp_path / "imitation" / "scalars" / "val_success.csv").read_text().split()
    assert [int(r.split(",")[0]) + 1 for r in rows] == validated_at
    assert (tmp_path / "best").is_dir() or summary["best_val_success"] == 0.0


def test_choice_targets_reach_the_batch_and_the_probe_scores_the_choice_head(demos):
    from mvla_rl.data.sampling import decision_choices
    from mvla_rl.training.memory_probe import MemoryProbe, held_out_episodes

    table = FrameTable([demos])
    idx = torch.arange(table.episode.shape[0])[None]
    is_init = torch.zeros_like(idx, dtype=torch.bool)
    action = {**TINY["action"], "choice_weight": 1.0, "choice_classes": 2}
    policy = policy_for(table, "memoryvla", {**TINY, "memory": {"length": 4, "heads": 2}, "action": action})
    build = BatchBuilder(table, policy.config, None)
    expected = decision_choices(table.action, table.episode, policy.config.action.chunk, 2)
    assert torch.equal(build(idx, is_init)["vla_action", "choice"][0], expected)
    assert ("vla_action", "choice") not in policy_inputs(build(idx, is_init)).keys(True)
    ids = held_out_episodes(table.action, table.episode, 4)
    probe = MemoryProbe(build, ids)
    labels = expected[probe.decision]
    assert set(labels.tolist()) == {0, 1}
    # a head that always answers place 1 is right on the decisions that move there
    torch.nn.init.zeros_(policy.choice_head[-1].weight)
    with torch.no_grad():
        policy.choice_head[-1].bias.copy_(torch.tensor([0.0, 1.0]))
    assert abs(probe(policy)["choice_accuracy"] - float((labels == 1).float().mean())) < 1e-6


def test_a_curriculum_draws_its_task_first_then_the_mixture_and_resumes_exactly(demos, tmp_path):
    rc3 = DemoConfig(tasks=["RememberColor3"], episodes=4, image_size=32, out_dir=str(tmp_path / "rc3"))
    other = str(collect_demos(rc3, False))
    with pytest.raises(ValueError, match="set both"):
        _cfg(demos, tmp_path, sampler="group", curriculum_task="RememberColor3")
    with pytest.raises(ValueError, match="not in the datasets' tasks"):
        train(_cfg(demos, tmp_path / "x", sampler="group", curriculum_task="PickPlace", curriculum_steps=2))
    shell_frames = len(DemoDataset(demos).frames)  # the table's first frames: the first dataset's
    kw = dict(datasets=[demos, other], sampler="group", curriculum_task="RememberColor3", curriculum_steps=3)
    kw["steps"] = 8
    drawn, build = [], BatchBuilder.__call__

    def spy(self, rows, is_init):
        drawn.append(rows.clone())
        return build(self, rows, is_init)

    with mock.patch.object(BatchBuilder, "__call__", spy):
        train(_cfg(demos, tmp_path / "a", **kw))
    assert len(drawn) == 8
    assert all(bool((rows >= shell_frames).all()) for rows in drawn[:3])  # RememberColor3's only
    assert any(bool((rows < shell_frames).any()) for rows in drawn[3:])  # then both tasks'
    assert train(_cfg(demos, tmp_path / "b", max_minutes=1e-9, **kw))["steps"] == 1  # "crashes"
    train(_cfg(demos, tmp_path / "b", **kw))
    a, b = (load_file(tmp_path / d / "final/model.safetensors") for d in ("a", "b"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    drawn.clear()  # streams: the mixture's streams start at their episodes' first frames
    inits = []

    def spy_init(self, rows, is_init):
        drawn.append(rows.clone())
        inits.append(is_init.clone())
        return build(self, rows, is_init)

    with mock.patch.object(BatchBuilder, "__call__", spy_init):
        train(_cfg(demos, tmp_path / "s", **(kw | {"sampler": "stream", "steps": 5})))
    assert all(bool((rows >= shell_frames).all()) for rows in drawn[:3])
    assert bool(inits[0][:, 0].all()) and bool(inits[3][:, 0].all())  # each sampler's first draw
