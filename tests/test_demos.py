"""Demo datasets: deterministic, resumable, atomic, and readable through TorchRL."""

from __future__ import annotations

import json

import pytest
import torch
from torchrl.data.replay_buffers.samplers import SliceSampler

from mvla_rl.data import DemoConfig, DemoDataset, collect_demos, episode_seed


def _cfg(tmp_path, name, **kw):
    base = {"tasks": ["ShellGameTouch", "InterceptFast"], "episodes": 3, "seed": 5, "workers": 1}
    return DemoConfig(**{**base, **kw, "out_dir": str(tmp_path / name)})


def test_same_seed_same_bytes_whatever_the_workers_or_interruptions(tmp_path):
    a = DemoDataset(collect_demos(_cfg(tmp_path, "a"), progress=False))
    b = DemoDataset(collect_demos(_cfg(tmp_path, "b", workers=2), progress=False))
    interrupted = _cfg(tmp_path, "c")
    collect_demos(interrupted, progress=False, limit=2)
    assert not (tmp_path / "c" / "card.json").exists()
    (tmp_path / "c" / "episodes" / "InterceptFast" / "000000.tmp-999").mkdir(
        parents=True
    )  # a crash's leftover
    c = DemoDataset(collect_demos(interrupted, progress=False))
    other_seed = DemoDataset(collect_demos(_cfg(tmp_path, "d", seed=6), progress=False))
    assert a.content_hash() == b.content_hash() == c.content_hash()
    assert a.content_hash() != other_seed.content_hash()
    assert not list((tmp_path / "c").rglob("*.tmp-*"))


def test_card_and_frames_describe_the_episodes(tmp_path):
    ds = DemoDataset(collect_demos(_cfg(tmp_path, "a"), progress=False))
    card = ds.card
    assert card["num_episodes"] == 6 and card["expert_success"] == {
        "ShellGameTouch": 1.0,
        "InterceptFast": 1.0,
    }
    assert [e["seed"] for e in card["episodes"][:3]] == [
        episode_seed(5, "ShellGameTouch", i) for i in range(3)
    ]
    assert sum(e["length"] for e in card["episodes"]) == len(ds) == card["frames"]
    ep = ds.episode(4)
    assert (ep["task_id"] == 1).all() and torch.equal(ep["step"], torch.arange(len(ep)))
    assert ep["is_init"][0] and not ep["is_init"][1:].any()
    assert ep["success"][-1] and ep["done"][-1] and not ep["done"][:-1].any()
    assert ep["observation", "image"].dtype == torch.uint8
    assert all("ball" in s for s in ep["language_instruction"])


def test_replay_buffer_samples_slices_of_one_episode(tmp_path):
    ds = DemoDataset(collect_demos(_cfg(tmp_path, "a", tasks=["ShellGameTouch"]), progress=False))
    rb = ds.replay_buffer(sampler=SliceSampler(slice_len=4, traj_key="episode"), batch_size=8)
    batch = rb.sample().reshape(2, 4)
    for row in batch:
        assert (row["episode"] == row["episode"][0]).all()
        assert torch.equal(row["step"], row["step"][0] + torch.arange(4))
        assert len(set(row["language_instruction"])) == 1


def test_changed_settings_and_corruption_are_clear_errors(tmp_path):
    cfg = _cfg(tmp_path, "a", tasks=["ShellGameTouch"], episodes=2)
    path = collect_demos(cfg, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        collect_demos(
            _cfg(tmp_path, "a", tasks=["ShellGameTouch"], episodes=2, image_size=32), progress=False
        )
    card = json.loads((path / "card.json").read_text())
    card["frames"] += 1
    (path / "card.json").write_text(json.dumps(card))
    with pytest.raises(ValueError, match="corrupt"):
        DemoDataset(path)
    (path / "card.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        DemoDataset(path)
    with pytest.raises(FileNotFoundError, match="not a finished demo dataset"):
        DemoDataset(tmp_path / "missing")
    with pytest.raises(KeyError, match="unknown task"):
        collect_demos(_cfg(tmp_path, "b", tasks=["Nope"]), progress=False)


def test_datasets_with_other_settings_in_one_process_get_their_own_env(tmp_path):
    from mvla_rl.data import DemoConfig, DemoDataset, collect_demos

    for size in (32, 48):
        cfg = DemoConfig(
            tasks=["InterceptSlow"], episodes=1, image_size=size, out_dir=str(tmp_path / f"d{size}")
        )
        frames = DemoDataset(collect_demos(cfg, progress=False)).frames
        assert frames["observation", "image"].shape[-1] == size


def test_a_worker_that_dies_is_an_error_that_names_the_fix_not_a_hang(tmp_path):
    import subprocess
    import sys

    # the classic one: a script without a main guard (each spawned worker imports it, and dies)
    script = tmp_path / "collect.py"
    script.write_text(
        "from mvla_rl.data import DemoConfig, collect_demos\n"
        "cfg = DemoConfig(tasks=['ShellGameTouch'], episodes=4, image_size=32,"
        f" out_dir={str(tmp_path / 'd')!r}, workers=2)\n"
        "collect_demos(cfg, progress=False)\n"
    )
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert out.returncode != 0
    assert "a demo-collection worker process died" in out.stderr
    assert "if __name__ == '__main__':" in out.stderr


def test_noise_injection_records_the_experts_action_at_the_states_the_noise_visits(tmp_path):
    import envs
    from envs.experts import ExpertPolicy

    clean = DemoDataset(collect_demos(_cfg(tmp_path, "clean", tasks=["ShellGameTouch"]), progress=False))
    noisy_cfg = _cfg(tmp_path, "noisy", tasks=["ShellGameTouch"], action_noise=0.5, noise_correlation=0.8)
    noisy = DemoDataset(collect_demos(noisy_cfg, progress=False))
    expert = ExpertPolicy(envs.task_class("ShellGameTouch"))
    a, b = clean.episode(0), noisy.episode(0)
    assert torch.equal(a["observation", "image"][0], b["observation", "image"][0])  # the same layout
    # the noise moved the tool off the expert's path ...
    n = min(len(a), len(b))
    assert (a["privileged"][1:n] - b["privileged"][1:n]).abs().max() > 1e-3
    # ... where it moved: while it holds for the cue, the scene is the clean one's
    first_move = int((a["action"][:, :3].abs().amax(-1) > 0).nonzero()[0])
    assert first_move > 0 and torch.equal(
        a["privileged"][: first_move + 1], b["privileged"][: first_move + 1]
    )
    # ... and every recorded action is the expert's own at the state it was recorded in
    for ep in (a, b):
        torch.testing.assert_close(ep["action"], expert(ep["privileged"]), rtol=0, atol=1e-6)
    assert "action_noise" not in clean.card and noisy.card["action_noise"] == 0.5
    assert noisy.content_hash() == DemoDataset(collect_demos(noisy_cfg, progress=False)).content_hash()
    with pytest.raises(ValueError, match="noise_correlation=1.0 in"):
        DemoConfig(action_noise=0.5, noise_correlation=1.0)
