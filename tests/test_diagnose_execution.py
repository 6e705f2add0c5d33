"""tools/diagnose_execution.py: per-task validation success of a run under each
execution candidate, in the documented report; a run without a checkpoint is named."""

from __future__ import annotations

import json

from tests.policy_utils import tiny_policy
from tests.recipe_runner import run_recipe


def test_diagnose_execution_reports_each_candidate_per_task(tmp_path):
    tiny_policy(with_memory=False).save_pretrained(tmp_path / "run/final")
    out = tmp_path / "report.json"
    args = [
        f"runs=[{tmp_path}/run]",
        "demos=null",
        "tasks=[ShellGameTouch]",
        "candidates=[{},{execution:{ensemble_chunks:2}},{execution:{ensemble_chunks:1}}]",
        "episodes=2",
        "num_envs=2",
        f"out={out}",
    ]
    printed = run_recipe("tools/diagnose_execution.py", args)
    report = json.loads(out.read_text())
    assert report["episodes"] == 2 and report["tasks"] == ["ShellGameTouch"]
    assert report["candidates"][2] == {"execution": {"ensemble_chunks": 1}}
    rows = report["runs"][str(tmp_path / "run")]
    assert len(rows) == 3 and all(set(r) == {"ShellGameTouch"} for r in rows)
    assert all(r["ShellGameTouch"] in (0.0, 0.5, 1.0) for r in rows)  # 2 episodes: a count over 2
    assert rows[0] == rows[1]  # the checkpoint's own execution is K = 2: the same episodes, the same draws
    timeouts = report["timeouts"][str(tmp_path / "run")]
    assert len(timeouts) == 3
    for t, r in zip(timeouts, rows, strict=True):
        assert 0.0 <= t["ShellGameTouch"] <= 1.0 - r["ShellGameTouch"]
    assert printed.count("ShellGameTouch") == 3
    # the checkpoint directory itself: the same checkpoint, the same episodes
    direct = tmp_path / "direct.json"
    run_recipe("tools/diagnose_execution.py", [f"runs=[{tmp_path}/run/final]", *args[1:-1], f"out={direct}"])
    assert json.loads(direct.read_text())["runs"][str(tmp_path / "run/final")] == rows
    missing = run_recipe("tools/diagnose_execution.py", [f"runs=[{tmp_path}/none]", *args[1:]], check=False)
    assert "no best/ or final/ checkpoint" in missing
