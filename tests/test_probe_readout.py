"""tools/probe_readout.py: a read-out head's learning on given tokens, and the tool end to end."""

from __future__ import annotations

import json

import torch

from mvla_rl.data import DemoConfig, collect_demos
from tests.policy_utils import tiny_policy
from tests.recipe_runner import run_recipe
from tools.probe_readout import head_error


def test_a_head_learns_a_small_variation_on_a_large_common_part_once_standardised():
    torch.manual_seed(0)
    y = torch.randint(0, 3, (300,)).float() - 1  # three answers, as three cups
    direction = torch.randn(64)
    x = 4.0 + torch.randn(64) + 0.03 * y[:, None] * direction + 0.01 * torch.randn(300, 64)
    guess = float(y[200:].abs().mean())  # the median answer, 0
    standardised = head_error(x, y, 200, 32, batch=4, steps=300, lr=5e-4, standardise=True, seed=0)
    raw = head_error(x, y, 200, 32, batch=4, steps=300, lr=5e-4, standardise=False, seed=0)
    assert standardised < 0.3 * guess
    assert raw > 2 * standardised


def test_the_probe_reports_ridge_and_head_errors_beside_guessing(tmp_path):
    demos = collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=6, image_size=32, out_dir=str(tmp_path / "d")), False
    )
    tiny_policy(True).save_pretrained(tmp_path / "policy")
    out = tmp_path / "readout.json"
    run_recipe(
        "tools/probe_readout.py",
        [f"checkpoint={tmp_path / 'policy'}", f"dataset={demos}", "steps=3", "batches=[2]", f"out={out}"],
    )
    report = json.loads(out.read_text())
    assert (report["episodes"], report["train_episodes"]) == (6, 4)
    assert set(report["ridge"]) == {"perceptual", "perceptual_mean", "cognitive"}
    assert set(report["heads"]) == {"raw_batch2", "standardised_batch2"}
    assert report["guess_error"] > 0 and all(
        v >= 0 for v in [*report["ridge"].values(), *report["heads"].values()]
    )
    assert report["token_spread"] > 0
