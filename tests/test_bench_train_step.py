"""The training-step benchmark compares the same computation with and without the savings."""

from __future__ import annotations

import json

import pytest

from tests.recipe_runner import run_recipe


@pytest.mark.parametrize(("policy", "variants"), [("framestack4", 5), ("reactive", 4)])
def test_every_variant_computes_the_same_loss(tmp_path, policy, variants):
    out = tmp_path / "step.json"
    run_recipe(
        "bench_train_step.py",
        [f"policy={policy}", "batch=2", "window=3", "episodes=4", "steps=1", "repeats=1", f"out={out}"],
    )
    result = json.loads(out.read_text())
    assert len(result["loss"]) == variants == len(result["step_s"])
    for check in ("loss", "grad_norm"):  # the same computation, the whole network in both
        values = list(result[check].values())
        assert len(values) == variants and max(values) - min(values) < 1e-5 * max(values), (check, values)
    assert result["grad_norm"]["current"] > 0
    assert result["frames_in_batch"] == 2 * 3 * (4 if policy == "framestack4" else 1)
    assert result["prompt"].endswith("{instruction}?") and result["bare_prompt_s"] > 0  # timed, not checked
    assert result["current_over_bare_prompt"] == result["step_s"]["current"] / result["bare_prompt_s"]
    optimizer = result["optimizer"]  # the fused update is timed against the default, and agrees with it
    assert optimizer["fused"] and optimizer["tensors"] > 50
    assert set(optimizer["step_s"]) == {"default", "fused"} and min(optimizer["step_s"].values()) > 0
    assert optimizer["max_weight_difference"] < 1e-5
    if policy == "framestack4":  # the windows' stacks share frames
        assert result["distinct_frames"] < result["frames_in_batch"]
