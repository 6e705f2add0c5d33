"""What the action ensemble does to trained policies: success per task on validation seeds
for each run and each execution candidate (config overrides that keep the weights).

    python tools/diagnose_execution.py                  # the main_5000 MemoryVLA and reactive runs
    python tools/diagnose_execution.py "runs=[runs/benchmark/cpu/main/memoryvla]" episodes=20
    python tools/diagnose_execution.py "runs=[RUN/final]" "candidates=[{execution:{ensemble_chunks:1}}]"

CogACT's adaptive ensemble averages each step's entry of the last K chunks with weights
exp(alpha * cos(entry, newest entry)). At alpha = 0.1 those weights lie within e^±0.1 of
each other: a chunk planned a step before, on the frame before, moves the action about as
much as the newest one, whether they agree or not. A larger alpha keeps the average where
they agree and follows the newest where they do not; K = 1 is the newest alone. A policy
whose network forgets gains from that carry, one that remembers can lose by it. Sampled
as the benchmark's validation is (DDIM from noise seed 0), never on the test seeds.
Writes ``out`` (JSON): ``{"episodes", "tasks", "candidates", "runs": {RUN: [{TASK: success}
per candidate]}, "timeouts": {RUN: [{TASK: share of episodes that ran to the step limit
unsuccessful} per candidate]}}``.
"""

from __future__ import annotations

import mvla_rl  # noqa: F401

# isort: split
import json
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from mvla_rl import MemoryVLAPolicy
from mvla_rl.data.atomic import write_json
from mvla_rl.data.demos import DemoDataset
from mvla_rl.evaluation.selection import validation_results
from mvla_rl.policy import CONFIG_FILE
from mvla_rl.training.imitation import best_checkpoint


def checkpoint_of(run: str | Path) -> Path:
    """A checkpoint directory as it is (e.g. a run's ``final/``), else the run's ``best/``
    (else ``final/``)."""
    return Path(run) if (Path(run) / CONFIG_FILE).is_file() else best_checkpoint(run)


@hydra.main(config_path="configs", config_name="diagnose_execution", version_base="1.3")
def main(cfg: DictConfig) -> None:
    t0 = time.perf_counter()
    candidates = OmegaConf.to_container(cfg.candidates, resolve=True)
    checkpoints = {str(run): checkpoint_of(run) for run in cfg.runs}  # all found before any rollout
    demo_seeds = {e["seed"] for e in DemoDataset(cfg.demos).card["episodes"]} if cfg.demos else set()
    report = {"episodes": cfg.episodes, "tasks": list(cfg.tasks), "candidates": candidates}
    report |= {"runs": {}, "timeouts": {}}
    for run, checkpoint in checkpoints.items():
        report["runs"][run], report["timeouts"][run] = [], []
        for overrides in candidates:
            policy = MemoryVLAPolicy.from_pretrained(checkpoint, config_overrides=overrides)
            results = {
                task: validation_results(policy, task, cfg.episodes, cfg.num_envs, demo_seeds)
                for task in cfg.tasks
            }
            rates = {task: r["success"] for task, r in results.items()}
            report["runs"][run].append(rates)
            report["timeouts"][run].append({task: r["timeouts"] for task, r in results.items()})
            shown = "  ".join(
                f"{task} {100 * r['success']:5.1f}% (timed out {100 * r['timeouts']:.0f}%)"
                for task, r in results.items()
            )
            print(f"{run}  {json.dumps(overrides)}:  {shown}", flush=True)
    write_json(Path(cfg.out), report)
    print(f"wrote {cfg.out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
