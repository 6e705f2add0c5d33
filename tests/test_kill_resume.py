"""Kill and resume: collection and training killed (SIGKILL) at random points, writes
included, then rerun until done, give exactly what an uninterrupted run gives, and leave no
temporary files behind."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mvla_rl.data import DemoConfig, DemoDataset, collect_demos

ROOT = Path(__file__).resolve().parents[1]
KILLS = 10

COLLECT = """
import sys
from mvla_rl.data import DemoConfig, collect_demos
cfg = DemoConfig(tasks=["ShellGameTouch"], episodes=24, image_size=32, out_dir=sys.argv[1])
print("ready", flush=True)
collect_demos(cfg, progress=False)
print("done", flush=True)
"""

TRAIN = """
import json, sys
from mvla_rl.training.imitation import TrainConfig, train
kw = json.loads(sys.argv[1])
cfg = TrainConfig(**kw)
print("ready", flush=True)
train(cfg)
print("done", flush=True)
"""


def _run_with_kills(code: str, args: list[str], seed: int, window: float) -> int:
    """Start ``code`` again and again, SIGKILL it at a random time ``window`` seconds
    after it is ready, ``KILLS`` times; then let it finish. Returns the kills that landed
    before it finished."""
    rng = random.Random(seed)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    kills = 0
    while True:
        proc = subprocess.Popen(
            [sys.executable, "-c", code, *args], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True
        )
        assert proc.stdout.readline().strip() == "ready"
        if kills >= KILLS:
            # read() drains what readline() already buffered; communicate() would not
            out = proc.stdout.read()
            assert proc.wait(timeout=600) == 0 and "done" in out
            return kills
        time.sleep(rng.uniform(0.0, window))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            kills += 1
        else:
            assert proc.returncode == 0
            return kills


def _leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp-" in p.name]


@pytest.mark.slow
def test_collection_killed_at_random_points_resumes_to_the_same_dataset(tmp_path):
    killed = tmp_path / "killed"
    # lives of up to 0.6 s: more work (24 episodes) than ten of them do on an idle machine
    kills = _run_with_kills(COLLECT, [str(killed)], seed=0, window=0.6)
    assert kills >= KILLS
    whole = collect_demos(
        DemoConfig(tasks=["ShellGameTouch"], episodes=24, image_size=32, out_dir=str(tmp_path / "whole")),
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
    kills = _run_with_kills(TRAIN, [json.dumps(kw)], seed=1, window=1.0)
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
