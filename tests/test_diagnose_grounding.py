"""tools/diagnose_grounding.py: which side of the tool the named cube lies on, learned or not."""

from __future__ import annotations

import json

import pytest
import torch
from omegaconf import OmegaConf

from envs.tasks.pick import PickPlace
from mvla_rl.data import DemoConfig, collect_demos
from mvla_rl.training.imitation import FrameTable
from tests.recipe_runner import run_recipe
from tools.diagnose_grounding import COLOURS, named_colour, rows_of


def test_every_instruction_names_its_colour():
    for template in PickPlace.TEMPLATES:
        for k, colour in enumerate(COLOURS):
            assert named_colour(template.format(colour)) == k
    with pytest.raises(ValueError, match="names none of"):
        named_colour("touch the cup that hides the ball")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("pick") / "demos"
    return str(
        collect_demos(
            DemoConfig(tasks=["PickPlace"], episodes=8, image_size=32, out_dir=str(out)), progress=False
        )
    )


def test_held_out_episodes_are_never_trained_on_and_the_colour_filter_keeps_its_own(demos):
    table = FrameTable([demos])
    cfg = OmegaConf.create({"dataset": demos, "colour": None, "held_out": 3, "frames": 2})
    train, held = rows_of(cfg, table)
    assert len(held) == 3 and (table.step[held] == 0).all()
    assert not set(table.episode[train].tolist()) & set(table.episode[held].tolist())
    assert set(table.step[train].tolist()) == {0, 1}
    colour = COLOURS[named_colour(table.text[int(held[0])])]
    cfg.colour, cfg.held_out = colour, 1
    train, held = rows_of(cfg, table)
    assert all(named_colour(table.text[int(i)]) == COLOURS.index(colour) for i in torch.cat([train, held]))
    cfg.colour = "purple"
    with pytest.raises(ValueError, match="choose one of"):
        rows_of(cfg, table)


def test_the_tool_writes_both_curves(demos, tmp_path):
    out = tmp_path / "g.json"
    args = [f"dataset={demos}", "steps=2", "eval_every=1", "held_out=2", "batch=4", f"out={out}"]
    args += ["overrides.action.chunk=4", "+overrides.action.width=32", "+overrides.action.depth=1"]
    printed = run_recipe("tools/diagnose_grounding.py", args)
    report = json.loads(out.read_text())
    assert report["held_out_episodes"] == 2 and report["train_frames"] > 0
    for name in ("policy", "reference"):
        assert [r["step"] for r in report[name]] == [1, 2], name
        assert all(r["side_accuracy"] in (0.0, 0.5, 1.0) for r in report[name]), name
    assert "held-out side accuracy" in printed
