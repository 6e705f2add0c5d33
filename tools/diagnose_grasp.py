"""Where a policy's grasps fail on a pick task, on validation seeds.

    python tools/diagnose_grasp.py                                   # the scripted expert (the reference)
    python tools/diagnose_grasp.py checkpoint=runs/benchmark/cpu/imagination/memoryvla/best \\
      demos=runs/benchmark/cpu/demos_imagination_32px out=outputs/diagnose_grasp_memoryvla.json

A ConveyorPick episode scores only once a cube is lifted in the closed gripper; a policy
at score 0 may never come near the cube or come near and never close. Per episode (and
averaged): the closest the tool came to the cube before the first grasp and how high
above it, where the gripper was first commanded shut, and how far the actions were from
the scripted expert's on the same states (``mvla_rl/evaluation/grasp.py``). Writes
``out`` (JSON): ``{"checkpoint", "task", "summary", "episodes": [per-episode report]}``.
"""

from __future__ import annotations

import mvla_rl  # noqa: F401

# isort: split
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

import envs
from mvla_rl import MemoryVLAPolicy
from mvla_rl.data.atomic import write_json
from mvla_rl.data.demos import DemoDataset
from mvla_rl.evaluation.grasp import grasp_report, summarise
from mvla_rl.evaluation.rollout import episode_traces
from mvla_rl.seeds import VALIDATION_SEED, held_out_seeds


@hydra.main(config_path="configs", config_name="diagnose_grasp", version_base="1.3")
def main(cfg: DictConfig) -> None:
    t0 = time.perf_counter()
    if cfg.checkpoint == "expert":
        policy, size = envs.make_expert(cfg.task), cfg.image_size
    else:
        overrides = OmegaConf.to_container(cfg.overrides, resolve=True)
        policy = MemoryVLAPolicy.from_pretrained(cfg.checkpoint, config_overrides=overrides, seed=0)
        size = policy.config.vision.image_size
    demo_seeds = {e["seed"] for e in DemoDataset(cfg.demos).card["episodes"]} if cfg.demos else set()
    seeds = held_out_seeds(cfg.task, cfg.episodes, VALIDATION_SEED, demo_seeds)
    keys = ["privileged", "action", ("next", "score")]
    traces = episode_traces(policy, cfg.task, seeds, cfg.num_envs, size, keys)
    reports = [grasp_report(cfg.task, *(t[k] for k in keys)) for t in traces]
    summary = summarise(reports)
    write_json(
        Path(cfg.out),
        {"checkpoint": str(cfg.checkpoint), "task": cfg.task, "summary": summary, "episodes": reports},
    )
    print("  ".join(f"{k} {v:.3g}" for k, v in summary.items()))
    print(f"wrote {cfg.out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
