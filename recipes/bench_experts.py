"""Scripted-expert success rate on every task, and the memoryless expert's beside it.

python recipes/bench_experts.py            # 200 seeds per task
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDict

import envs
from mvla_rl.data import episode_seed
from mvla_rl.data.atomic import write_json


def success_rate(task: str, seeds: list[int], batch: int, memoryless: bool) -> tuple[float, float]:
    """(success rate, mean final score) of the expert over ``seeds``."""
    env = envs.MvlaEnv(task, num_scenes=batch)
    expert = envs.make_expert(task, memoryless=memoryless)
    steps = envs.task_class(task).max_steps
    wins, scores = [], []
    for start in range(0, len(seeds), batch):
        chunk = seeds[start : start + batch]
        chunk = chunk + chunk[-1:] * (batch - len(chunk))
        td = env.reset(TensorDict({envs.SEED_KEY: torch.tensor(chunk)}, [batch]))
        traj = env.rollout(steps, expert, auto_reset=False, tensordict=td, break_when_any_done=False)
        done = traj["next", "done"].squeeze(-1)
        end = torch.where(done.any(1), done.float().argmax(1), torch.full((batch,), steps - 1))
        rows = torch.arange(batch)
        n = min(batch, len(seeds) - start)
        wins += traj["next", "success"].squeeze(-1)[rows, end][:n].tolist()
        scores += traj["next", "score"].squeeze(-1)[rows, end][:n].tolist()
    env.close()
    return float(np.mean(wins)), float(np.mean(scores))


@hydra.main(config_path="configs", config_name="bench_experts", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    tasks = envs.TASKS if cfg.tasks == "all" else list(cfg.tasks)
    results = {"episodes": cfg.episodes, "seed": cfg.seed, "tasks": {}}
    for task in tasks:
        start = time.perf_counter()
        seeds = [episode_seed(cfg.seed, task, i) for i in range(cfg.episodes)]
        rate, score = success_rate(task, seeds, cfg.batch, memoryless=False)
        row = {"success": rate, "score": score, "chance": envs.task_class(task).chance}
        if envs.task_class(task).kind == "memory":
            row["memoryless_success"], row["memoryless_score"] = success_rate(task, seeds, cfg.batch, True)
        row["seconds"] = time.perf_counter() - start
        results["tasks"][task] = row
        extra = (
            f" | memoryless {row['memoryless_success']:.1%} (chance {row['chance']:.1%})"
            if "memoryless_success" in row
            else ""
        )
        print(f"{task:20s} expert {rate:6.1%} score {score:5.1f}{extra}  [{row['seconds']:.0f}s]", flush=True)
    write_json(Path(cfg.out), results)
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
