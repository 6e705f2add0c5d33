"""LeRobot datasets in and out: round trips through v2.1 and v3.0, and training on an import."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from mvla_rl.data.lerobot import export_lerobot, import_lerobot


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "d"
    cfg = DemoConfig(tasks=["ShellGameTouch", "PickPlace"], episodes=2, image_size=32, out_dir=str(out))
    return collect_demos(cfg, progress=False)


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_export_then_import_gives_back_actions_states_instructions_and_frames(demos, tmp_path, version):
    exported = export_lerobot(demos, tmp_path / "lerobot", version=version)
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == version and info["total_episodes"] == 4
    assert info["features"]["observation.images.image"]["dtype"] == "video"
    assert info["features"]["action"]["shape"] == [7]
    data = sorted((exported / "data").rglob("*.parquet"))
    assert len(data) == (4 if version == "v2.1" else 1)  # v3 packs episodes into files
    columns = set(pq.read_schema(data[0]).names)
    assert {
        "action",
        "observation.state",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    } <= columns
    back = DemoDataset(import_lerobot(exported, tmp_path / "imported"))
    ref = DemoDataset(demos).frames
    got = back.frames
    assert got.shape == ref.shape
    torch.testing.assert_close(got["action"], ref["action"].float(), rtol=0, atol=0)
    torch.testing.assert_close(got["observation", "state"], ref["observation", "state"], rtol=0, atol=0)
    assert got["language_instruction"].tolist() == ref["language_instruction"].tolist()
    torch.testing.assert_close(got["episode"], ref["episode"], rtol=0, atol=0)
    torch.testing.assert_close(got["step"], ref["step"], rtol=0, atol=0)
    err = (got["observation", "image"].float() - ref["observation", "image"].float()).abs()
    assert err.mean() < 4.0, err.mean()  # H.264 at crf 18, 32 px frames
    assert np.percentile(err.numpy(), 99) < 40


def test_a_policy_trains_twenty_steps_on_an_imported_dataset(demos, tmp_path):
    from mvla_rl.training.imitation import TrainConfig, train
    from tests.policy_utils import tiny_training

    imported = import_lerobot(export_lerobot(demos, tmp_path / "lerobot"), tmp_path / "imported", task="mine")
    cfg = TrainConfig(**tiny_training([imported], tmp_path / "run"))
    summary = train(cfg)
    assert summary["steps"] == 20 and summary["tasks"] == ["mine"]
    assert (tmp_path / "run/final/model.safetensors").exists()


def test_import_errors_name_the_problem(demos, tmp_path):
    with pytest.raises(FileNotFoundError, match="not a LeRobot dataset"):
        import_lerobot(tmp_path, tmp_path / "x")
    exported = export_lerobot(demos, tmp_path / "lerobot")
    with pytest.raises(
        KeyError, match=r"no video feature 'observation.images.wrist'.*observation.images.image"
    ):
        import_lerobot(exported, tmp_path / "x", camera="wrist")
    with pytest.raises(FileExistsError, match="not empty"):
        export_lerobot(demos, exported)
    info = json.loads((exported / "meta/info.json").read_text())
    info["codebase_version"] = "v1.6"
    (exported / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="unknown LeRobot codebase_version 'v1.6'"):
        import_lerobot(exported, tmp_path / "y")


def test_the_recipe_exports_and_imports(demos, tmp_path):
    from tests.recipe_runner import run_recipe

    out = run_recipe(
        "lerobot.py", ["direction=export", f"source={demos}", f"out={tmp_path / 'l'}", "version=v2.1"]
    )
    assert "exported" in out and (tmp_path / "l/meta/episodes.jsonl").exists()
    run_recipe("lerobot.py", [f"source={tmp_path / 'l'}", f"out={tmp_path / 'i'}"])
    assert len(DemoDataset(tmp_path / "i")) == len(DemoDataset(demos))
    err = run_recipe("lerobot.py", ["direction=sideways", "source=a", "out=b"], check=False)
    assert "direction must be one of" in err
