"""Collection throughput with 1 and 2 worker processes (TorchRL collectors).

    python recipes/bench_collectors.py

For each policy (the scripted expert: env-bound; the default MemoryVLA policy:
policy-bound), frames per second of a ``Collector`` over ``num_envs`` scenes in one
process, and of a ``MultiSyncCollector`` over ``workers`` processes holding
``num_envs / workers`` scenes each. One process gets all the machine's threads; each
of N workers gets 1 / N of them. Writes JSON.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

import envs
from mvla_rl import MemoryVLAPolicy, PolicyConfig
from mvla_rl.data.atomic import write_json
from mvla_rl.evaluation.rollout import make_collector


def measure(policy, task: str, num_envs: int, workers: int, frames: int, batch_steps: int) -> float:
    """Frames per second after the first batch (start-up is not timed); a batch is
    ``batch_steps`` steps of every scene."""
    cpus = os.cpu_count() or 1
    torch.set_num_threads(cpus if workers < 2 else 1)
    fpb = num_envs * batch_steps
    total = (max(frames // fpb, 2) + 1) * fpb
    collector = make_collector(
        policy, task, num_envs, workers, [], 64, fpb, total, max(1, cpus // max(1, workers))
    )
    it = iter(collector)
    next(it)
    start, n = time.perf_counter(), 0
    for batch in it:
        n += batch.numel()
    rate = n / (time.perf_counter() - start)
    collector.shutdown()
    return rate


@hydra.main(config_path="configs", config_name="bench_collectors", version_base="1.3")
def main(cfg: DictConfig) -> None:
    results = {
        "task": cfg.task,
        "num_envs": cfg.num_envs,
        "batch_steps": cfg.batch_steps,
        "cpus": os.cpu_count(),
        "policies": {},
    }
    memory = MemoryVLAPolicy(PolicyConfig.memoryvla(), seed=0).eval()
    policies = {
        "scripted expert": (envs.make_expert(cfg.task), cfg.expert_frames),
        "MemoryVLA (default config)": (memory, cfg.policy_frames),
    }
    for name, (policy, frames) in policies.items():
        row = {}
        for workers in cfg.workers:
            row[f"{workers}_workers"] = measure(
                policy, cfg.task, cfg.num_envs, workers, frames, cfg.batch_steps
            )
        row["speedup"] = row[f"{cfg.workers[-1]}_workers"] / row[f"{cfg.workers[0]}_workers"]
        results["policies"][name] = row
        print(
            f"{name:28s} "
            + "  ".join(f"{w} worker(s): {row[f'{w}_workers']:7.1f} frames/s" for w in cfg.workers)
            + f"  ({row['speedup']:.2f}x)",
            flush=True,
        )
    write_json(Path(cfg.out), results)
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
