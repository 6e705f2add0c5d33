"""recipes/finetune_rl.py end to end on a tiny policy: the report, the BC regulariser, resume,
the critic warm-up."""

from __future__ import annotations

import csv
import json

import torch

from mvla_rl.data import DemoConfig, collect_demos
from tests.policy_utils import tiny_policy
from tests.recipe_runner import run_recipe


def test_finetune_reports_before_and_after_regularises_with_demos_and_resumes(tmp_path):
    policy = tiny_policy(True)
    policy.normalizer.low.fill_(-1.0)
    policy.normalizer.high.fill_(1.0)
    policy.save_pretrained(tmp_path / "policy")
    demo_cfg = DemoConfig(tasks=["ShellGameTouch"], episodes=2, image_size=32, out_dir=str(tmp_path / "d"))
    demos = collect_demos(demo_cfg, False)
    results = tmp_path / "rl.json"
    common = [
        f"policy={tmp_path / 'policy'}",
        "task=ShellGameTouch",
        "num_envs=2",
        "steps_per_env=4",
        "epochs=1",
        "minibatch=4",
        "eval_every=1",
        "eval_episodes=2",
        "eval_envs=2",
        "critic_warmup=0",
        "dppo.bc_coef=0.5",
        "dppo.act_steps=2",  # two actions per call: a macro action through MultiAction
        f"bc_dataset={demos}",
        "bc_batch=1",
        "bc_window=2",
        f"out_dir={tmp_path / 'run'}",
        f"results={results}",
    ]
    run_recipe("finetune_rl.py", [*common, "iterations=2"])
    report = json.loads(results.read_text())["ShellGameTouch"]
    assert report["episodes"] == 2 and 0.0 <= report["before"] <= 1.0 and 0.0 <= report["after"] <= 1.0
    bc = list((tmp_path / "run").rglob("loss_bc.csv"))
    assert len(bc) == 1
    values = [float(row[1]) for row in csv.reader(bc[0].open())]
    assert len(values) == 2 and all(v > 0 for v in values)  # the demo loss entered every iteration
    first = torch.load(tmp_path / "run/checkpoint.pt", weights_only=False)
    assert first["iteration"] == 2 and len(first["curve"]) == 2  # test seeds: before, after
    assert [v[0] for v in first["validation"]] == [0, 1]  # validation: before, every iteration but the last
    run_recipe("finetune_rl.py", [*common, "iterations=3"])  # resumes at iteration 2
    resumed = torch.load(tmp_path / "run/checkpoint.pt", weights_only=False)
    assert resumed["iteration"] == 3 and resumed["curve"][:2] == first["curve"]
    assert resumed["validation"][:2] == first["validation"]
    assert (tmp_path / "run/final/model.safetensors").exists()
    assert (tmp_path / "run/success_curve.png").exists()


def test_critic_warmup_leaves_the_actor_untouched(tmp_path):
    policy = tiny_policy(True)
    policy.save_pretrained(tmp_path / "policy")
    args = [
        f"policy={tmp_path / 'policy'}",
        "task=ShellGameTouch",
        "num_envs=2",
        "steps_per_env=4",
        "epochs=2",
        "minibatch=4",
        "eval_episodes=1",
        "eval_envs=1",
        "iterations=1",
        "critic_warmup=1",
        "lr_critic=1e-2",
        f"out_dir={tmp_path / 'run'}",
        f"results={tmp_path / 'rl.json'}",
    ]
    run_recipe("finetune_rl.py", args)
    state = torch.load(tmp_path / "run/checkpoint.pt", weights_only=False)
    before = policy.state_dict()
    expert = {k: v for k, v in state["policy"].items() if k.startswith("expert.")}
    assert expert and all(torch.equal(v, before[k]) for k, v in expert.items())
    critic = [float(row[1]) for row in csv.reader(next((tmp_path / "run").rglob("loss_critic.csv")).open())]
    assert len(critic) == 1 and critic[0] > 0
    opt = state["optimizer"]["state"]
    assert opt, "the critic's optimiser moments exist: the critic was updated"


def test_finetune_collects_with_two_worker_processes_and_moves_their_weights(tmp_path):
    policy = tiny_policy(True)
    policy.normalizer.low.fill_(-1.0)
    policy.normalizer.high.fill_(1.0)
    policy.save_pretrained(tmp_path / "policy")
    args = [
        f"policy={tmp_path / 'policy'}",
        "task=ShellGameTouch",
        "num_envs=2",
        "workers=2",
        "steps_per_env=4",
        "epochs=1",
        "minibatch=4",
        "eval_every=5",
        "eval_episodes=1",
        "eval_envs=1",
        "iterations=2",
        "critic_warmup=0",
        "lr_actor=1e-2",
        f"out_dir={tmp_path / 'run'}",
        f"results={tmp_path / 'rl.json'}",
    ]
    run_recipe("finetune_rl.py", args)
    state = torch.load(tmp_path / "run/checkpoint.pt", weights_only=False)
    assert state["iteration"] == 2
    ends = list((tmp_path / "run").rglob("train_success.csv"))
    assert len(ends) == 1 and len(list(csv.reader(ends[0].open()))) == 2  # two batches from the workers
    before = tiny_policy(True).state_dict()
    expert = [k for k in state["policy"] if k.startswith("expert.")]
    assert any(not torch.equal(state["policy"][k], before[k]) for k in expert)  # updated from their batches
