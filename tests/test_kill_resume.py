"""Kill and resume: collection and training killed (SIGKILL) at random points, writes
included, then rerun until done, give exactly what an uninterrupted run gives, and leave no
temporary files behind."""

from __future__ import annotations

import random
import signal
import time
from pathlib import Path

import pytest
import torch

from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from tests.recipe_runner import forkserver

KILLS = 10


def _collect(out_dir: str, ready) -> None:
    ready.set()
    collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=48, image_size=32, out_dir=out_dir), progress=False
    )


def _train(kw: dict, ready) -> None:
    from mvla_rl.training.imitation import TrainConfig, train

    torch.set_num_threads(1)
    cfg = TrainConfig(**kw)
    ready.set()
    train(cfg)


def _run_with_kills(target, args: tuple, seed: int, window: float) -> int:
    """Run ``target(*args, ready)`` in a process again and again, SIGKILL it at a random time
    ``window`` seconds after it sets ``ready``, ``KILLS`` times; then let it finish. Returns
    the kills that landed before it finished. The processes are forked from a server that
    has imported the library once (``tests.recipe_runner.forkserver``), so that a life is spent
    on the work, not on imports; a SIGKILL ends one as it ends any process."""
    rng = random.Random(seed)
    ctx = forkserver()
    kills = 0
    while True:
        ready = ctx.Event()
        proc = ctx.Process(target=target, args=(*args, ready))
        proc.start()
        assert ready.wait(timeout=120) or proc.exitcode is not None
        if kills >= KILLS:
            proc.join(timeout=600)
            assert proc.exitcode == 0
            return kills
        time.sleep(rng.uniform(0.0, window))
        if proc.is_alive():
            proc.kill()
            proc.join()
            assert proc.exitcode == -signal.SIGKILL
            kills += 1
        else:
            proc.join()
            assert proc.exitcode == 0
            return kills


def _leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp-" in p.name]


@pytest.mark.slow
def test_collection_killed_at_random_points_resumes_to_the_same_dataset(tmp_path):
    killed = tmp_path / "killed"
    # lives of up to 0.3 s: more work (48 episodes) than ten of them do on an idle machine
    kills = _run_with_kills(_collect, (str(killed),), seed=0, window=0.3)
    assert kills >= KILLS
    whole = collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=48, image_size=32, out_dir=str(tmp_path / "whole")),
        progress=False,
    )
    assert DemoDataset(killed).content_hash() == DemoDataset(whole).content_hash()
    assert _leftovers(killed) == []


@pytest.mark.slow
def test_training_killed_at_random_points_resumes_to_the_same_weights(tmp_path):
    from mvla_rl.training.imitation import TrainConfig, train
    from tests.policy_utils import tiny_training

    data = collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=3, image_size=32, out_dir=str(tmp_path / "d")),
        progress=False,
    )
    kw = tiny_training([data], tmp_path / "killed", steps=200, checkpoint_every=1)
    kills = _run_with_kills(_train, (kw,), seed=1, window=1.0)
    assert kills >= KILLS
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the killed runs: the same kernels, the same float results
    try:
        train(TrainConfig(**{**kw, "out_dir": str(tmp_path / "whole")}))
    finally:
        torch.set_num_threads(threads)
    a = torch.load(tmp_path / "killed/checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "whole/checkpoint.pt", weights_only=False)
    assert a["step"] == b["step"] == 200
    for k in b["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=0, atol=0, msg=k)
    assert _leftovers(tmp_path / "killed") == []
