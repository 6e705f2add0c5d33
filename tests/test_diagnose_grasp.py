"""Where grasps fail (mvla_rl/evaluation/grasp.py, tools/diagnose_grasp.py): the scripted
expert's own episodes read as grasps in reach with its actions; the same states with the
gripper never shut read as no grasp, and a non-pick task is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

import envs
from mvla_rl.evaluation.grasp import REACH_CM, grasp_report, summarise
from mvla_rl.evaluation.rollout import episode_traces
from mvla_rl.seeds import VALIDATION_SEED, held_out_seeds
from tests.policy_utils import tiny_policy
from tests.recipe_runner import run_recipe

TASK = "ConveyorPickMid"
KEYS = ["privileged", "action", ("next", "score")]


@pytest.fixture(scope="module")
def expert_traces():
    seeds = held_out_seeds(TASK, 2, VALIDATION_SEED)
    return episode_traces(envs.make_expert(TASK), TASK, seeds, 2, 32, KEYS)


def test_expert_episodes_grasp_in_reach_with_its_own_actions(expert_traces):
    assert len(expert_traces) == 2
    for trace in expert_traces:
        steps = len(trace["action"])
        assert all(len(v) == steps for v in trace.values())  # one row per step, the episode whole
        report = grasp_report(TASK, *(trace[k] for k in KEYS))
        assert report["score"] == 60.0 and report["grasped"]  # 3 cubes grasped and placed
        assert report["closest_xy_cm"] < REACH_CM and report["steps_in_reach"] > 0
        assert report["first_close"]["xy_cm"] < REACH_CM and abs(report["first_close"]["height_cm"]) < 1.0
        assert 30 < report["first_close"]["step"] < 60  # the first cube reaches the grasp line near step 45
        assert report["move_error"] == 0.0 and report["grip_agreement"] == 1.0
    summary = summarise([grasp_report(TASK, *(t[k] for k in KEYS)) for t in expert_traces])
    assert summary["grasped"] == summary["came_within_reach"] == summary["commanded_close"] == 1.0


def test_gripper_never_shut_reads_as_no_grasp(expert_traces):
    privileged, action, _ = (expert_traces[0][k] for k in KEYS)
    held = np.zeros_like(action)  # no move, the gripper halfway: never a close command
    report = grasp_report(TASK, privileged, held, np.zeros(len(action)))
    assert not report["grasped"] and report["close_commands"] == 0 and report["first_close"] is None
    assert report["grip_agreement"] == 0.0  # the expert always commands open or shut, never 0
    assert report["move_error"] > 0.1
    with pytest.raises(ValueError, match="obj_pos"):
        grasp_report("ShellGameTouch", privileged, action, np.zeros(len(action)))
    with pytest.raises(ValueError, match="one step per row"):
        grasp_report(TASK, privileged, action[:-1], np.zeros(len(action)))


def test_diagnose_grasp_recipe_reports_a_checkpoint(tmp_path):
    tiny_policy(with_memory=False).save_pretrained(tmp_path / "final")
    out = tmp_path / "grasp.json"
    args = [f"checkpoint={tmp_path}/final", "task=PickPlace", "episodes=2", "num_envs=2", f"out={out}"]
    printed = run_recipe("tools/diagnose_grasp.py", args)
    report = json.loads(out.read_text())
    assert report["task"] == "PickPlace" and report["summary"]["episodes"] == 2 == len(report["episodes"])
    assert 0.0 <= report["summary"]["grip_agreement"] <= 1.0 and report["summary"]["closest_xy_cm"] > 0
    assert "wrote" in printed
