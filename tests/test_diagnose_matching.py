"""tools/diagnose_matching.py: its pairs show the cue and then the choices, and its
classifier learns a comparison it can learn; end to end, the documented report."""

from __future__ import annotations

import importlib.util
import json

import pytest
import torch
from omegaconf import OmegaConf

from envs.base import TaskSim
from envs.registry import task_class
from mvla_rl.encoders.vit import ConvStem
from tests.recipe_runner import ROOT, run_recipe

spec = importlib.util.spec_from_file_location("diagnose_matching", ROOT / "tools/diagnose_matching.py")
dm = importlib.util.module_from_spec(spec)
spec.loader.exec_module(dm)


def test_pairs_hold_the_cue_then_the_choices_and_the_cued_slot():
    x, y = dm.matching_pairs("RememberColor3", range(3), 32)
    assert x.shape == (3, 6, 32, 32) and x.dtype == torch.uint8
    for i, seed in enumerate(range(3)):
        sim = TaskSim(task_class("RememberColor3"))
        sim.reset(seed)
        assert y[i] == sim.task.target
    cue, choices = x[:, :3].float(), x[:, 3:].float()
    assert ((cue - choices).abs().mean((1, 2, 3)) > 1).all()  # the scene changed: cue gone, cubes shown


@pytest.mark.slow  # a learning run of 30 s each
@pytest.mark.parametrize("net", ["cnn", "vit_conv"])
def test_matcher_learns_which_third_of_the_frame_matches_the_cue(net):
    g = torch.Generator().manual_seed(0)
    n = 256
    palette = (torch.rand(9, 3, generator=g) * 255).to(torch.uint8)  # nine colours, as the task's
    colours = torch.stack([torch.randperm(9, generator=g)[:3] for _ in range(n)])  # three per layout
    y = torch.randint(0, 3, (n,), generator=g)
    x = torch.zeros(n, 6, 32, 32, dtype=torch.uint8)
    x[:, :3] = palette[colours[torch.arange(n), y]][:, :, None, None]  # the cue: band y's colour
    for k in range(3):  # three vertical bands
        x[:, 3:, :, 10 * k : 10 * k + 10] = palette[colours[:, k]][:, :, None, None]
    cfg = OmegaConf.create({"seed": 0, "lr": 1e-3, "weight_decay": 0.0, "batch": 64, "net": net})
    r = dm.fit_and_score(x[:200], y[:200], x[200:], y[200:], cfg, 3, updates=300)
    assert r["train_accuracy"] > 0.9 and r["test_accuracy"] > 0.8


def test_the_vit_matchers_differ_only_in_their_stem_and_a_bad_net_is_refused():
    patch, conv = dm.matcher(32, 3, "vit_patch"), dm.matcher(32, 3, "vit_conv")
    assert type(patch.vit.patch) is torch.nn.Conv2d and isinstance(conv.vit.patch, ConvStem)
    assert conv(torch.rand(2, 6, 32, 32)).shape == (2, 3)
    with pytest.raises(ValueError, match="unknown net 'mlp'"):
        dm.matcher(32, 3, "mlp")


def test_the_memory_matcher_is_the_policys_path_and_reads_the_cue_through_its_bank():
    net = dm.matcher(
        32, 3, "memory", {"memory": {"key_init": "query"}, "vision": {"stem": "conv"}}, "attention"
    )
    w = net.memory.layers[0].attn.in_proj_weight
    assert torch.equal(w[:64], w[64:128])  # the policy's memory fields reach its stream
    assert isinstance(net.encoder.dino.patch, ConvStem)  # and its vision fields its towers
    x = torch.rand(2, 6, 32, 32, requires_grad=True)
    logits = net(x)
    assert logits.shape == (2, 3)
    (grad,) = torch.autograd.grad(logits[0].sum(), x)
    assert grad[0, :3].abs().sum() > 0  # the cue frame reaches the logits (through the bank)
    assert grad[1].abs().sum() == 0  # and each pair is read alone
    for readout in ("mean", "flat"):
        assert dm.matcher(32, 3, "memory", {}, readout)(x.detach()).shape == (2, 3)
    with pytest.raises(ValueError, match="unknown readout 'max'"):
        dm.matcher(32, 3, "memory", {}, "max")


def test_diagnose_matching_writes_its_report(tmp_path):
    out = tmp_path / "m.json"
    args = ["sizes=[4,8]", "test_episodes=6", "updates=[1,2]", "batch=4", f"out={out}"]
    printed = run_recipe("tools/diagnose_matching.py", args)
    report = json.loads(out.read_text())
    assert [(f["layouts"], f["updates"]) for f in report["fits"]] == [(4, 1), (4, 2), (8, 1), (8, 2)]
    assert report["net"] == "cnn" and report["test_episodes"] == 6 and report["without_cue"]["layouts"] == 8
    assert abs(report["chance"] - 1 / 3) < 1e-9 and 1 / 3 <= report["test_majority"] <= 1
    for r in [*report["fits"], report["without_cue"]]:
        hits = r["test_accuracy"] * 6  # a count of the 6 test layouts
        assert 0 <= r["train_accuracy"] <= 1 and abs(hits - round(hits)) < 1e-5
    assert "cue frame blanked" in printed
    args = [
        "net=memory",
        "readout=mean",
        "+policy.memory.qk_norm=true",
        "sizes=[4]",
        "updates=[1]",
        "loss=mse",
    ]
    run_recipe(
        "tools/diagnose_matching.py", [*args, "test_episodes=2", "batch=2", "without_cue=false", f"out={out}"]
    )
    report = json.loads(out.read_text())
    assert report["policy"] == {"memory": {"qk_norm": True}} and report["readout"] == "mean"
    assert report["loss"] == "mse" and all(0 <= f["test_accuracy"] <= 1 for f in report["fits"])


def test_a_regressed_place_names_the_slot_nearest_it_and_a_bad_loss_is_refused():
    x = torch.zeros(3, 6, 32, 32, dtype=torch.uint8)
    y = torch.tensor([0, 1, 2])
    cfg = OmegaConf.create(
        {"seed": 0, "lr": 0.0, "weight_decay": 0.0, "batch": 3, "net": "cnn", "loss": "mse"}
    )
    r = dm.fit_and_score(x, y, x, y, cfg, 3, updates=1)  # one output for all: one slot named of three
    assert abs(r["test_accuracy"] - 1 / 3) < 1e-6
    with pytest.raises(ValueError, match="unknown loss 'hinge'"):
        dm.fit_and_score(x, y, x, y, OmegaConf.merge(cfg, {"loss": "hinge"}), 3, updates=1)


def test_diagnose_matching_refuses_a_task_without_a_colour_cue(tmp_path):
    err = run_recipe(
        "tools/diagnose_matching.py", ["task=ShellGameTouch", f"out={tmp_path}/m.json"], check=False
    )
    assert "ShellGameTouch is not a RememberColor task" in err
