"""tools/diagnose_fit.py end to end: the fit probe's curve and baseline, the outcome counts,
the counterfactual layouts, the cue read-outs."""

from __future__ import annotations

import json

import torch

from mvla_rl.data import DemoConfig, collect_demos
from mvla_rl.keys import CHUNK_KEY
from mvla_rl.training.imitation import BatchBuilder, FrameTable, policy_for
from tests.policy_utils import tiny_policy
from tests.recipe_runner import run_recipe


def test_diagnose_fit_reports_the_fit_curve_and_the_training_layout_outcomes(tmp_path):
    demos = collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=3, image_size=32, out_dir=str(tmp_path / "d")), False
    )
    policy = tiny_policy(True)
    policy.save_pretrained(tmp_path / "policy")
    out = tmp_path / "fit.json"
    args = [
        f"dataset={demos}",
        "frames=4",
        "steps=2",
        "batch=2",
        "eval_every=1",
        f"checkpoint={tmp_path / 'policy'}",
        "episodes=3",
        "max_steps=4",
        "counterfactual=1",
        "cue.probe=true",
        "cue.decision=true",
        "cue.train_fraction=0.67",
        f"out={out}",
    ]
    run_recipe("tools/diagnose_fit.py", args)
    report = json.loads(out.read_text())
    assert "policy" not in report  # the checkpoint's probes run the checkpoint's own policy
    fit = report["fit"]
    assert fit["policy"] == "reactive"  # the config's default, trained fresh by the fit probe
    assert [c["step"] for c in fit["curve"]] == [1, 2] and all(len(c["mae"]) == 3 for c in fit["curve"])
    table = FrameTable([str(demos)])  # the baseline: predicting the mean first action of the 4 frames
    frames = torch.linspace(0, len(table) - 1, 4).long()
    build = BatchBuilder(table, policy_for(table, "reactive", {"action": {"chunk": 8}}).config, None)
    true = build(frames[:, None], torch.ones(4, 1, dtype=torch.bool))[CHUNK_KEY][:, 0, 0, :3]
    expected = (true - true.mean(0)).abs().mean(0).tolist()
    torch.testing.assert_close(torch.tensor(fit["mean_action_mae"]), torch.tensor(expected))
    layouts = report["training_layouts"]
    counts = layouts["outcomes"]
    assert layouts["episodes"] == 3 and sum(counts.values()) == 3
    assert layouts["success"] == counts["success"] / 3
    assert counts["unfinished"] == 3  # 4 steps at 5 cm per step cannot reach a cup from the start
    assert len(report["decision_error"]) == 3 and all(e >= 0 for e in report["decision_error"])
    cf = report["counterfactual"]  # one held-out layout, the ball under each of the 3 cups
    assert (cf["layouts"], cf["targets"], cf["unfinished"], cf["success"]) == (1, 3, 3, 0.0)
    assert cf["layouts_by_successes"] == [1, 0, 0, 0]
    cue = report["cue"]  # the ball's cup read out from the first frames: fitted on 2, scored on 1
    assert (cue["train_episodes"], cue["held_out_episodes"]) == (2, 1)
    names = {f"{n}_{s}" for n in ("checkpoint", "fresh") for s in ("perceptual", "cognitive")}
    assert set(cue["accuracy"]) == names | {"pixels"}
    assert all(a in (0.0, 1.0) for a in cue["accuracy"].values()) and cue["majority_class"] in (0.0, 1.0)
    decision = report["decision"]  # the cue and the target from the decision frame's tokens
    assert (decision["train_episodes"], decision["held_out_episodes"]) == (2, 1)
    tokens = {"perceptual", "cognitive", "perceptual_mem", "cognitive_mem"}
    assert set(decision["accuracy"]) == {"cue", "target"} and set(decision["accuracy"]["cue"]) == tokens
    assert decision["accuracy"]["cue"] == decision["accuracy"]["target"]  # the shell game's cue is its target
    lo, hi = decision["frames_since_cue"]  # the cups stop after the ball is covered
    assert 1 <= lo <= hi
    for stream in ("perceptual", "cognitive"):  # the tiny policy's bank has both
        at = decision["attention_on_cue"][stream]
        assert 0 <= at["mass"] <= 1 and 0 < at["share_of_entries"] <= 1


def test_the_memory_probe_scores_held_out_decision_frames(tmp_path):
    demos = collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=3, image_size=32, out_dir=str(tmp_path / "d")), False
    )
    out = tmp_path / "memory.json"
    args = [f"dataset={demos}", "policy=memoryvla", "steps=0", "memory.steps=2", "memory.held_out=1"]
    args += ["memory.rows=2", "memory.window=4", "memory.keyframe_weight=1", "eval_every=1", f"out={out}"]
    run_recipe("tools/diagnose_fit.py", args)
    probe = json.loads(out.read_text())["memory"]
    assert probe["policy"] == "memoryvla" and probe["train_episodes"] == 2 and probe["held_out_episodes"] == 1
    assert probe["lr"] == 5e-4 and probe["seed"] == 0  # the settings that decide when the memory emerges
    assert [c["step"] for c in probe["curve"]] == [1, 2] and all(len(c["mae"]) == 3 for c in probe["curve"])
    table = FrameTable([str(demos)])  # one held-out episode: the median baseline is 0
    assert probe["median_action_mae"] == [0.0, 0.0, 0.0]
    last = table.episode == table.episode.max()
    moves = table.action[last, :3].abs().sum(-1) > 0
    assert not moves[0] and moves.any()  # the expert holds through the cue, then moves
