"""The imagination probe: the ridge read-out, and tools/probe_imagination.py end to end."""

from __future__ import annotations

import json

import pytest
import torch

from mvla_rl.data import DemoConfig, collect_demos
from mvla_rl.evaluation.probes import ridge_probe
from tests.recipe_runner import run_recipe
from tests.test_imagination import _pp_policy


@pytest.mark.parametrize("features", [5, 400])  # fewer features than rows (primal), more (dual)
def test_ridge_probe_reads_a_linear_quantity_and_not_noise(features):
    torch.manual_seed(0)
    latent = torch.randn(300, 3)  # features that mix a few factors, as tokens do, plus noise
    x = latent @ torch.randn(3, features) + 0.1 * torch.randn(300, features)
    linear = latent @ torch.tensor([[1.0, 0.0], [0.5, -1.0], [0.0, 2.0]])
    noise = torch.randn(300, 2)
    found = ridge_probe(x, linear, 200)
    assert found["error"] < 0.1 * float(linear.norm(dim=-1).mean())
    missing = ridge_probe(x, noise, 200)["error"]  # nothing to read: about the spread of the target
    spread = float((noise[200:] - noise[:200].mean(0)).norm(dim=-1).mean())
    assert 0.9 * spread < missing < 1.6 * spread


@pytest.mark.parametrize("features", [6, 150])  # the Gram path, and the dual one (more features than rows)
def test_ridge_probe_is_the_ridge_fit_on_standardised_features(features):
    torch.manual_seed(1)
    x = (torch.randn(120, features) * torch.linspace(0.1, 10, features) + 50.0).double()  # offset, scaled
    y = torch.randn(120, 2, dtype=torch.float64)
    a = (x[:100] - x[:100].mean(0)) / (x[:100].std(0) + 1e-6)
    w = torch.linalg.solve(
        a.T @ a + 3.0 * torch.eye(features, dtype=a.dtype), a.T @ (y[:100] - y[:100].mean(0))
    )
    pred = ((x[100:] - x[:100].mean(0)) / (x[:100].std(0) + 1e-6)) @ w + y[:100].mean(0)
    expected = float((pred - y[100:]).norm(dim=-1).mean())
    found = ridge_probe(x, y, 100, penalties=(3.0,))
    assert found["penalty"] == 3.0 and found["error"] == pytest.approx(expected, rel=1e-9)


def test_ridge_probe_refuses_a_split_with_an_empty_side():
    with pytest.raises(ValueError, match="n_train"):
        ridge_probe(torch.randn(10, 3), torch.randn(10, 2), 10)


def test_probe_reports_each_token_set_beside_the_references(tmp_path):
    demos = collect_demos(
        DemoConfig(tasks=["InterceptMedium"], episodes=4, image_size=32, out_dir=str(tmp_path / "d")), False
    )
    _pp_policy(refresh=1).save_pretrained(tmp_path / "policy")
    out, figure = tmp_path / "probe.json", tmp_path / "probe.png"
    run_recipe(
        "tools/probe_imagination.py",
        [
            f"checkpoint={tmp_path / 'policy'}",
            f"dataset={demos}",
            "horizons=[1,4]",
            "train_fraction=0.5",
            "episodes_at_once=3",  # two groups: the frames of both are put back in order
            f"out={out}",
            f"figure={figure}",
        ],
    )
    report = json.loads(out.read_text())
    assert report["field"] == "ball_pos" and report["horizons"] == [1, 4]
    assert (report["train_episodes"], report["held_out_episodes"]) == (2, 2)
    errors = report["error_m"]
    tokens = {"perceptual", "perceptual_mem", "imagination", "integrated"}
    world_model = {"world_model_input", "world_model_features"}
    assert set(errors) == tokens | world_model | {"position_now", "state_now"}
    assert all(len(v) == 2 and all(e >= 0 for e in v) for v in errors.values())
    # the ball rolls: standing still is worse 4 steps ahead than 1; position and velocity
    # now read out the position ahead far better than assuming it stands still
    assert errors["position_now"][1] > errors["position_now"][0] > 0
    assert errors["state_now"][1] < 0.5 * errors["position_now"][1]
    fitted, scored = report["rows"][1]
    assert fitted > 0 and scored > 0 and report["rows"][0][0] > fitted  # fewer frames have a frame 4 ahead
    assert report["imagination_vs_perceptual_at_4"] == errors["imagination"][1] / errors["perceptual"][1]
    assert figure.stat().st_size > 0
