"""Linear read-outs of a memory task's cue: the labels are the layouts' hidden targets, and
the probe separates what is in the features from what is not."""

from __future__ import annotations

import pytest
import torch

import envs
from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from mvla_rl.evaluation.probes import cue_labels, linear_probe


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


def test_cue_labels_are_the_layouts_hidden_targets(tmp_path):
    demos = collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=4, image_size=32, out_dir=str(tmp_path / "d")), False
    )
    ds = DemoDataset(demos)
    labels = cue_labels("ShellGameTouch", [e["seed"] for e in ds.card["episodes"]])
    first = ds.frames["step"] == 0
    layout = envs.task_class("ShellGameTouch").layout()
    recorded = layout.get(ds.frames["privileged"][first], "target").squeeze(-1).long()  # the ball's cup
    assert labels.tolist() == recorded.tolist()
    colours = cue_labels("RememberColor3", [1, 2, 3, 4, 5, 6])  # palette indices of the cued cube
    assert colours.min() >= 0 and colours.max() < len(envs.task_class("RememberColor3").PALETTE)
    assert len(colours.unique()) > 1 and torch.equal(
        colours, cue_labels("RememberColor3", [1, 2, 3, 4, 5, 6])
    )
