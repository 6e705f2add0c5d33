"""Evaluation through collectors: fixed held-out episodes, correct counting, CIs, figure data."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

import envs
from envs.base import TaskSim
from envs.robot import ACTION_DIM, STATE_DIM
from mvla_rl.data import episode_seed
from mvla_rl.evaluation.attention import attention_maps, cue_steps, save_attention_figure
from mvla_rl.evaluation.rollout import EvalConfig, evaluate_policy, make_collector
from mvla_rl.evaluation.stats import wilson_interval
from mvla_rl.evaluation.video import replay_frames
from mvla_rl.policy import MemoryVLAPolicy
from mvla_rl.seeds import held_out_seeds
from tests.policy_utils import tiny_policy


def test_wilson_interval_values():
    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-3
    assert (
        abs(wilson_interval(100, 100)[1] - 1.0) < 1e-12 and abs(wilson_interval(100, 100)[0] - 0.963) < 1e-3
    )


def test_expert_scores_full_marks_on_the_held_out_seeds_and_memoryless_does_not():
    cfg = EvalConfig(episodes=12, num_envs=4, video_episodes=1)
    r = evaluate_policy(envs.make_expert("RememberColor3"), "RememberColor3", cfg, image_size=32)
    assert r["episodes"] == 12 and r["success"] == 1.0 and r["score"] == 100.0 and r["timeouts"] == 0.0
    assert sorted(e.seed for e in r["results"]) == sorted(held_out_seeds("RememberColor3", 12))
    video = [e for e in r["results"] if e.frames is not None]
    assert len(video) == 1 and video[0].frames.shape[1:] == (32, 32, 3)
    assert len(video[0].frames) == len(video[0].actions) == video[0].length
    # the viewing video: the episode replayed from its seed and actions at 224 px; at the
    # policy's size the replay is the episode itself, pixel for pixel
    assert video[0].video.shape == (video[0].length, 224, 224, 3)
    again = replay_frames("RememberColor3", video[0].seed, video[0].actions, 32)
    np.testing.assert_array_equal(again, video[0].frames)
    forgetful = evaluate_policy(
        envs.make_expert("RememberColor3", memoryless=True), "RememberColor3", cfg, image_size=32
    )
    assert forgetful["success"] < 1.0  # the same episodes, guessed after the cue is gone
    assert forgetful["timeouts"] == 0.0  # a guess is a wrong touch, not no touch


def test_a_policy_that_never_touches_times_out_every_episode():
    still = torch.nn.Linear(STATE_DIM, ACTION_DIM)
    with torch.no_grad():
        still.weight.zero_()
        still.bias.zero_()
    policy = TensorDictModule(still, in_keys=[("observation", "state")], out_keys=["action"])
    r = evaluate_policy(policy, "ShellGameTouch", EvalConfig(episodes=2, num_envs=2), image_size=32)
    assert r["success"] == 0.0 and r["timeouts"] == 1.0
    assert all(e.length == envs.max_steps("ShellGameTouch") for e in r["results"])


def test_two_worker_processes_play_the_same_episodes():
    expert = envs.make_expert("ShellGameTouch")
    one = evaluate_policy(expert, "ShellGameTouch", EvalConfig(episodes=8, num_envs=4), image_size=32)
    two = evaluate_policy(
        expert, "ShellGameTouch", EvalConfig(episodes=8, num_envs=4, workers=2), image_size=32
    )
    key = lambda r: sorted((e.seed, e.success, e.length) for e in r["results"])  # noqa: E731
    assert key(one) == key(two)


def test_worker_processes_act_on_their_own_weights_until_they_are_sent():
    """An in-place optimiser step reaches the workers only through update_policy_weights_()
    (RL fine-tuning's), never in the middle of their calls."""
    linear = torch.nn.Linear(STATE_DIM, ACTION_DIM)
    with torch.no_grad():
        linear.weight.zero_()
        linear.bias.fill_(0.1)
    policy = TensorDictModule(linear, in_keys=[("observation", "state")], out_keys=["action"])
    seeds = held_out_seeds("ShellGameTouch", 8)
    collector = make_collector(policy, "ShellGameTouch", 2, 2, seeds, 32, frames_per_batch=4, total_frames=-1)
    try:
        batches = iter(collector)
        assert (next(batches)["action"] == torch.tensor(0.1)).all()
        with torch.no_grad():
            linear.bias.fill_(0.2)  # updated in place, not sent
        assert (next(batches)["action"] == torch.tensor(0.1)).all()
        collector.update_policy_weights_()
        assert (next(batches)["action"] == torch.tensor(0.2)).all()
    finally:
        collector.shutdown()


def test_ray_workers_play_the_same_episodes():
    pytest.importorskip("ray")
    expert = envs.make_expert("ShellGameTouch")
    one = evaluate_policy(expert, "ShellGameTouch", EvalConfig(episodes=8, num_envs=4), image_size=32)
    ray = evaluate_policy(
        expert, "ShellGameTouch", EvalConfig(episodes=8, num_envs=4, workers=2, backend="ray"), image_size=32
    )
    key = lambda r: [(e.seed, e.success, e.length) for e in r["results"]]  # noqa: E731
    assert key(one) == key(ray)  # scene by scene, in order


def test_demo_seeds_are_refused_as_test_seeds():
    clash = {episode_seed(7, "ShellGameTouch", 3)}
    with pytest.raises(ValueError, match="demo seeds"):
        evaluate_policy(
            envs.make_expert("ShellGameTouch"),
            "ShellGameTouch",
            EvalConfig(episodes=4, num_envs=2, seed=7),
            clash,
        )


def test_memory_attention_is_recorded_in_the_tensordict_and_mapped_to_episode_steps(tmp_path):
    policy = tiny_policy(True, vision={"image_size": 32}).record_memory_attention()
    r = evaluate_policy(policy, "ShellGameTouch", EvalConfig(episodes=2, num_envs=2, video_episodes=1))
    records = next(e for e in r["results"] if e.frames is not None).extra["attention"]
    att, slots = attention_maps(records, "perceptual")
    assert att[0].sum() == 0  # the first step has an empty bank
    torch.testing.assert_close(torch.tensor(att[1:].sum(1)), torch.ones(len(att) - 1, dtype=torch.float64))
    assert (
        att[1:, :][torch.triu(torch.ones_like(torch.tensor(att[1:])), diagonal=1).bool()] == 0
    ).all()  # only the past
    assert slots[1, 0] == 0 and (slots[4, :4] == [0, 1, 2, 3]).all()  # L = 4 entries, steps 0-3
    kept = slots[5, :4].tolist()  # then consolidation merges two neighbours: 4 of the steps 0-4, in order
    assert kept[0] == 0 and kept == sorted(set(kept)) and set(kept) < {0, 1, 2, 3, 4}
    # the figure, headed by the episode and with the cue's steps marked
    ep = next(e for e in r["results"] if e.frames is not None)
    sim = TaskSim(envs.task_class("ShellGameTouch"))
    sim.reset(ep.seed)
    assert cue_steps("ShellGameTouch", ep.seed) == sim.task.cue_len and cue_steps("PickPlace", 1) is None
    path = save_attention_figure(
        records, tmp_path / "a.png", ("perceptual",), title="t", cue=sim.task.cue_len
    )
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and not list(tmp_path.glob(".*tmp*"))


def test_execution_is_chosen_on_validation_seeds_and_a_tie_keeps_the_first(tmp_path, monkeypatch):
    from mvla_rl.evaluation import selection
    from mvla_rl.seeds import HELD_OUT_SEED, VALIDATION_SEED

    path = tiny_policy(with_memory=False).save_pretrained(tmp_path / "policy")
    seen = []
    rates = {"A": {2: 0.4, 1: 0.8}, "B": {2: 0.4, 1: 0.2}}

    def fake_evaluate(policy, task, cfg, exclude):  # success by task and K, as a table of outcomes
        k = policy.config.execution.ensemble_chunks
        seen.append((task, k, cfg.seed, cfg.episodes, cfg.num_envs, policy.seed, exclude))
        return {"success": rates[task][k]}

    monkeypatch.setattr(selection, "evaluate_policy", fake_evaluate)
    k1 = {"execution": {"ensemble_chunks": 1}}
    got = selection.select_execution({"best": path}, ["A", "B"], [{}, k1], 10, 20, {7})
    assert got["chosen"] == k1 and got["checkpoint"] == "best" and got["episodes"] == 10
    assert got["validation"] == {"best": pytest.approx([0.4, 0.5])} and got["checkpoints"] == ["best"]
    assert {s[2] for s in seen} == {VALIDATION_SEED} != {HELD_OUT_SEED}  # never the test episodes
    assert {(s[3], s[4], s[5]) for s in seen} == {(10, 10, 0)} and all(s[6] == {7} for s in seen)
    assert [(s[0], s[1]) for s in seen] == [("A", 2), ("B", 2), ("A", 1), ("B", 1)]
    rates.update(A={2: 0.16, 1: 0.2}, B={2: 0.18, 1: 0.14})  # 17 of 100 each (as floats, 0.34 > 0.33999...)
    tie = selection.select_execution({"best": path}, ["A", "B"], [{}, k1], 50, 10, set())
    assert tie["chosen"] == {} and tie["validation"]["best"] == [0.17, 0.17]  # the earlier (its own) kept
    with pytest.raises(ValueError, match="needs a checkpoint and a candidate"):
        selection.select_execution({"best": path}, ["A"], [], 6, 10, set())


def test_the_checkpoint_is_chosen_with_the_execution_and_identical_weights_are_validated_once(
    tmp_path, monkeypatch
):
    from mvla_rl.evaluation import selection

    def key(policy):  # the weights tell the checkpoints apart
        return round(float(next(policy.parameters()).sum()), 4)

    best = tiny_policy(with_memory=False).save_pretrained(tmp_path / "best")
    final = tiny_policy(with_memory=False, seed=1).save_pretrained(tmp_path / "final")
    same = shutil.copytree(best, tmp_path / "same")  # a best/ saved at the last validation
    which = {key(MemoryVLAPolicy.from_pretrained(d)): n for n, d in (("best", best), ("final", final))}
    # best/ validates best with its own ensemble (K = 2), final/ better than any without it
    rates = {("best", 2): 0.6, ("best", 1): 0.3, ("final", 2): 0.2, ("final", 1): 0.7}
    seen = []

    def fake_evaluate(policy, task, cfg, exclude):
        seen.append((which[key(policy)], policy.config.execution.ensemble_chunks))
        return {"success": rates[seen[-1]]}

    monkeypatch.setattr(selection, "evaluate_policy", fake_evaluate)
    k1 = {"execution": {"ensemble_chunks": 1}}
    pick = {"best": best, "final": final}
    assert selection.same_weights(best, same) and not selection.same_weights(best, final)
    got = selection.select_execution(pick, ["A"], [{}, k1], 10, 10, set())
    assert got["validation"] == {"best": [0.6, 0.3], "final": [0.2, 0.7]}
    assert got["checkpoint"] == "final" and got["chosen"] == k1  # the best pair, not per checkpoint
    assert seen == [("best", 2), ("best", 1), ("final", 2), ("final", 1)]
    seen.clear()
    twice = selection.select_execution({"best": best, "final": same}, ["A"], [{}, k1], 10, 10, set())
    assert twice["validation"] == {"best": [0.6, 0.3], "final": [0.6, 0.3]} and twice["checkpoint"] == "best"
    assert seen == [("best", 2), ("best", 1)]  # identical weights validated once
