"""Adapting the world model: the recipe end to end, exact resume, the settings guard, and
data parallelism with 2 CPU processes (gloo)."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from mvla_rl.config import WorldModelConfig
from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from mvla_rl.data.sampling import history_indices
from mvla_rl.imagination.metrics import future_clips
from mvla_rl.imagination.world_model import LatentVideoWorldModel
from mvla_rl.training.world_model import (
    WorldModelTrainConfig,
    adapt_world_model,
    clips_per_task,
    evaluate_world_model,
)
from tests.recipe_runner import run_recipe
from tests.test_distributed import _port

MODEL = {"horizon": 2, "vae_channels": (8, 16, 16), "unet_channels": (32, 32), "text_width": 16}


@pytest.fixture(scope="module")
def moving(tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("wm") / "demos"
    cfg = DemoConfig(tasks=["InterceptMedium"], episodes=10, image_size=32, out_dir=str(out))
    return str(collect_demos(cfg, False))


def _cfg(data: str, out, **kw) -> WorldModelTrainConfig:
    base = dict(
        dataset=data,
        model=WorldModelConfig(**MODEL),
        steps=4,
        vae_steps=2,
        batch=2,
        eval_clips=2,
        eval_steps_full=2,
        checkpoint_every=2,
        progress=False,
        out_dir=str(out),
    )
    return WorldModelTrainConfig(**(base | kw))


def test_recipe_reports_metrics_beside_the_copy_baseline(moving, tmp_path):
    out = tmp_path / "run"
    args = [f"dataset={moving}", f"out_dir={out}", "steps=3", "vae_steps=1", "batch=2", "eval_clips=2"]
    args += ["eval_steps_full=2", "progress=false", "model.horizon=2", "model.text_width=16"]
    stdout = run_recipe(
        "train_world_model.py", [*args, "model.vae_channels=[8,16,16]", "model.unet_channels=[32,32]"]
    )
    for name in ("copy_current_frame", "true_future_latents", "imagined_futures.png"):
        assert name in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == 3 and metrics["horizon"] == 2 and metrics["held_out_clips"] == 2
    names = ("world_model_1_step", "world_model_full", "copy_current_frame", "true_future_latents")
    for name in names:
        m = metrics[name]
        assert 0 < m["mse"] and 0 < m["psnr"] < 100 and -1 <= m["ssim"] <= 1 and m["epe"] >= 0
    assert metrics["per_task"] == {"InterceptMedium": {name: metrics[name] for name in names}}  # one task
    untrained = metrics["world_model_1_step"]["ssim"]  # 3 steps: not yet a model
    assert metrics["copy_current_frame"]["ssim"] > untrained
    assert (out / "imagined_futures.png").stat().st_size > 0
    assert torch.load(out / "checkpoint.pt", weights_only=False)["step"] == 3


def test_metrics_per_task_are_the_clips_of_each_task(moving):
    ds = DemoDataset(moving)
    images = ds.frames["observation", "image"].contiguous()
    wm = LatentVideoWorldModel(dataclasses.replace(WorldModelConfig(**MODEL), image_size=32))
    history = history_indices(ds.frames["episode"], wm.cfg.past_frames + 1)
    current, future = future_clips(ds.frames["episode"].numpy(), ds.frames["step"].numpy(), 2, 1)
    assert len(current) >= 6
    current, future = current[:6], future[:6]
    tasks = ["A", "B", "A", "A", "B", "A"]  # two made-up tasks over the same clips
    texts = ds.frames["language_instruction"].tolist()
    metrics, _ = evaluate_world_model(wm, images, history, texts, current, future, 2, 0, tasks)
    per = metrics["per_task"]
    assert list(per) == ["A", "B"]
    for name in ("world_model_1_step", "copy_current_frame"):
        for key in ("mse", "ssim", "epe"):  # the clip means: 4 clips of A, 2 of B
            whole = (4 * per["A"][name][key] + 2 * per["B"][name][key]) / 6
            assert whole == pytest.approx(metrics[name][key], rel=1e-6)
    assert per["A"]["copy_current_frame"]["mse"] != per["B"]["copy_current_frame"]["mse"]


def test_resume_continues_exactly_and_refuses_other_settings(moving, tmp_path):
    adapt_world_model(_cfg(moving, tmp_path / "straight", steps=6))
    adapt_world_model(_cfg(moving, tmp_path / "split", steps=4))
    adapt_world_model(_cfg(moving, tmp_path / "split", steps=6))
    a = torch.load(tmp_path / "straight/checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "split/checkpoint.pt", weights_only=False)
    assert a["step"] == b["step"] == 6
    for k, v in a["model"].items():
        torch.testing.assert_close(b["model"][k], v, rtol=0, atol=0, msg=k)
    with pytest.raises(ValueError, match=r"other settings \(lr\)"):
        adapt_world_model(_cfg(moving, tmp_path / "split", steps=8, lr=3e-4))
    other = dataclasses.replace(WorldModelConfig(**MODEL), past_frames=0)
    with pytest.raises(ValueError, match=r"other settings \(model\)"):
        adapt_world_model(_cfg(moving, tmp_path / "split", steps=8, model=other))


def _rank(rank: int, world: int, port: int, data: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    torch.set_num_threads(1)
    adapt_world_model(_cfg(data, out, steps=3, vae_steps=1, checkpoint_every=3))


def test_ranks_stay_identical_under_data_parallelism(moving, tmp_path):
    mp.spawn(_rank, args=(2, _port(), moving, str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "checkpoint.rank1.pt", weights_only=False)
    assert a["step"] == b["step"] == 3
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0, msg=k)
    assert not torch.equal(a["rng"]["torch"], b["rng"]["torch"])  # own shards and noise
    assert json.loads((tmp_path / "metrics.json").read_text())["ranks"] == 2
    torch.manual_seed(0)
    init = LatentVideoWorldModel(dataclasses.replace(WorldModelConfig(**MODEL), image_size=32)).state_dict()
    assert sum(not torch.equal(init[k], v) for k, v in a["model"].items()) > 10  # the steps did train


def test_the_autoencoder_is_frozen_once_the_unet_trains(moving, tmp_path):
    adapt_world_model(_cfg(moving, tmp_path / "vae", steps=2, vae_steps=2))
    adapt_world_model(_cfg(moving, tmp_path / "both", steps=5, vae_steps=2))
    a = torch.load(tmp_path / "vae/checkpoint.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "both/checkpoint.pt", weights_only=False)["model"]
    vae = [k for k in a if k.startswith("vae.")]
    unet = [k for k in a if k.startswith("unet.")]
    assert vae and unet
    for k in vae:
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=0, msg=k)
    assert sum(not torch.equal(a[k], b[k]) for k in unet) > 10  # stage 2 trained the UNet alone


def test_held_out_clips_are_drawn_per_task():
    task = np.array([1] * 200 + [0] * 5)  # one task of long episodes, one of short ones
    pick = clips_per_task(task, 4, seed=0)
    assert np.bincount(task[pick]).tolist() == [4, 4]  # each task its own 4, not 8 of the long one's
    assert len(set(pick.tolist())) == 8
    assert np.bincount(task[clips_per_task(task, 10, seed=0)]).tolist() == [5, 10]  # all of a short task
    assert len(clips_per_task(np.zeros(0, dtype=np.int64), 4, seed=0)) == 0


def test_bench_world_model_reports_each_task_beside_copying(tmp_path):
    out = tmp_path / "bench.json"
    args = ["tasks=[InterceptMedium,ConveyorPickMid]", "image_sizes=[32]", "episodes=6", f"out={out}"]
    args += [f"out_dir={tmp_path / 'work'}", "adapt.steps=3", "adapt.vae_steps=1", "adapt.batch=2"]
    stdout = run_recipe("bench_world_model.py", [*args, "adapt.eval_clips=2"])
    report = json.loads(out.read_text())
    size = report["sizes"]["32"]
    assert size["past_frames"] == 2 and size["held_out_clips"] == 4  # 2 clips of each task
    assert set(size["tasks"]) == {"InterceptMedium", "ConveyorPickMid"}
    for task, m in size["tasks"].items():
        names = {"world_model_1_step", "world_model_full", "copy_current_frame", "true_future_latents"}
        assert set(m) == names
        assert 0 < m["copy_current_frame"]["psnr"] < 100 and m["copy_current_frame"]["epe"] >= 0
        assert f"| 32 | {task} |" in stdout
