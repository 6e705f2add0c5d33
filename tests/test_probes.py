"""Linear read-outs of a memory task's cue: the labels are the layouts' hidden targets, and
the probe separates what is in the features from what is not."""

from __future__ import annotations

import pytest
import torch

import envs
from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from mvla_rl.data.sampling import decision_frames, episode_bounds
from mvla_rl.evaluation.probes import cue_on_view, decision_tokens, layout_labels, linear_probe
from mvla_rl.training.imitation import BatchBuilder, FrameTable, policy_inputs
from tests.policy_utils import tiny_policy


def test_linear_probe_reads_out_a_linear_label_and_not_a_random_one():
    g = torch.Generator().manual_seed(0)
    y = torch.randint(0, 3, (300,), generator=g)
    x = torch.randn(300, 20, generator=g)
    x[:, 0] += 8.0 * y  # the label lies along one direction (8 sd apart), among noise
    assert linear_probe(x, y, 200) == 1.0
    shuffled = y[torch.randperm(300, generator=g)]  # a label the features do not carry
    assert linear_probe(x, shuffled, 200) < 0.5
    with pytest.raises(ValueError, match="n_train must leave rows on both sides"):
        linear_probe(x, y, 300)


def test_layout_labels_are_the_layouts_hidden_cue_and_target(tmp_path):
    demos = collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=4, image_size=32, out_dir=str(tmp_path / "d")), False
    )
    ds = DemoDataset(demos)
    labels = layout_labels("ShellGameTouch", [e["seed"] for e in ds.card["episodes"]])
    first = ds.frames["step"] == 0
    layout = envs.task_class("ShellGameTouch").layout()
    recorded = layout.get(ds.frames["privileged"][first], "target").squeeze(-1).long()  # the ball's cup
    assert labels["cue"].tolist() == labels["target"].tolist() == recorded.tolist()
    on_view = cue_on_view("ShellGameTouch", ds.frames["privileged"])  # the ball for its first 1-5 frames
    steps = ds.frames["step"]
    assert on_view[first].all() and not on_view[steps >= 5].any()
    with pytest.raises(ValueError, match="PickPlace shows no cue"):
        cue_on_view("PickPlace", ds.frames["privileged"])
    remember = layout_labels("RememberColor3", [1, 2, 3, 4, 5, 6])
    colours = remember["cue"]  # palette indices of the cued cube
    assert colours.min() >= 0 and colours.max() < len(envs.task_class("RememberColor3").palette())
    assert len(colours.unique()) > 1 and torch.equal(
        colours, layout_labels("RememberColor3", [1, 2, 3, 4, 5, 6])["cue"]
    )
    assert set(remember["target"].tolist()) <= {0, 1, 2}  # the slot of the matching cube


def test_decision_tokens_are_the_tokens_of_the_episode_replayed_up_to_its_decision(tmp_path):
    demos = collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=3, image_size=32, out_dir=str(tmp_path / "d")), False
    )
    table = FrameTable([str(demos)])
    policy = tiny_policy(True)
    build = BatchBuilder(table, policy.config, None)
    decision = torch.nonzero(decision_frames(table.action, table.episode)).squeeze(-1)
    assert len(decision) == 3
    tokens, attention = decision_tokens(policy, build, decision)
    starts = episode_bounds(table.episode)[0][decision]
    assert (decision - starts).unique().numel() > 1  # the episodes decide at different steps
    for i, (start, end) in enumerate(zip(starts.tolist(), decision.tolist(), strict=True)):
        idx = torch.arange(start, end + 1)[None]
        is_init = torch.zeros_like(idx, dtype=torch.bool)
        is_init[:, 0] = True
        td = policy_inputs(build(idx, is_init))
        with torch.no_grad():
            p, c = policy.encode(td[0])
            p_mem, c_mem, _ = policy.memory.sequence(p[None], c[None], is_init, policy.memory.empty((1,)))
        torch.testing.assert_close(tokens["perceptual"][i], p[-1])
        torch.testing.assert_close(tokens["cognitive"][i], c[-1])
        torch.testing.assert_close(tokens["perceptual_mem"][i], p_mem[0, -1])
        torch.testing.assert_close(tokens["cognitive_mem"][i], c_mem[0, -1])
        assert not torch.allclose(p_mem[0, -1], p[-1])  # the bank of the frames before changed them
        held = min(end - start, policy.config.memory.length)  # the frames before the decision, merged
        times = attention["perceptual_time"][i, :held]
        assert attention["perceptual_valid"][i].sum() == held and times[0] == 0
        assert (times[1:] > times[:-1]).all() and times[-1] <= end - start - 1
        torch.testing.assert_close(attention["perceptual"][i].sum(), torch.tensor(1.0))
    reactive = tiny_policy(False)  # no bank: the decision frames' own tokens, nothing replayed
    tokens, none = decision_tokens(reactive, BatchBuilder(table, reactive.config, None), decision)
    assert set(tokens) == {"perceptual", "cognitive"} and none is None
    td = build(decision[:, None], torch.ones(3, 1, dtype=torch.bool))[:, 0]
    with torch.no_grad():
        p, c = reactive.encode(policy_inputs(td))
    torch.testing.assert_close(tokens["perceptual"], p)
    torch.testing.assert_close(tokens["cognitive"], c)
