"""``make demo`` end to end at toy sizes: both policies trained, tested and compared."""

from __future__ import annotations

import json
import re

from tests.recipe_runner import run_recipe


def test_the_demo_trains_both_policies_and_prints_them_side_by_side(tmp_path):
    out = run_recipe(
        "demo.py",
        [
            f"out_dir={tmp_path}",
            "demo_episodes=3",
            "eval_episodes=2",
            "eval_envs=2",
            "train.steps=2",
            "train.batch=2",
            "train.window=2",
            "train.warmup=1",
            "train.checkpoint_every=2",
            "+train.overrides.action.inference_steps=2",
        ],
    )
    last = out.strip().splitlines()[-1]
    assert re.fullmatch(
        r"demo: memoryvla \d+% \[\d+, \d+\] vs reactive \d+% \[\d+, \d+\] on ShellGameTouch \(2 episodes\)",
        last,
    ), last
    report = json.loads((tmp_path / "demo.json").read_text())
    assert set(report["methods"]) == {"memoryvla", "reactive"}
    assert all(m["episodes"] == 2 for m in report["methods"].values())
    assert report["minutes"] > 0 and report["commit"]
    assert report["command"].startswith("python recipes/demo.py ") and "train.steps=2" in report["command"]
    assert list(tmp_path.glob("memoryvla_ShellGameTouch_*.mp4")) and list(tmp_path.glob("reactive_*.mp4"))
    assert (tmp_path / "memoryvla_ShellGameTouch_memory_attention.png").exists()
