"""The demonstration: a policy with memory against one without, on a memory task (~9 minutes on 2 cores).

    python recipes/demo.py        # make demo

Collects scripted demos of one memory task (ShellGameTouch: the ball is shown, the cups
cover it, the robot must touch the cup that hides it), trains MemoryVLA and the reactive
policy on them side by side (one process each, the cores shared out), tests both on the
same held-out seeds, and prints their success with 95% intervals; writes a video of each
and the memory-attention figure of MemoryVLA's first test episode under ``out_dir``. The
last line reads ``demo: memoryvla NN% [lo, hi] vs reactive NN% [lo, hi] on TASK (N
episodes)``.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from mvla_rl import MemoryVLAPolicy
from mvla_rl.data import DemoConfig, collect_demos
from mvla_rl.data.atomic import write_json
from mvla_rl.evaluation.rollout import EvalConfig, evaluate_policy
from mvla_rl.training.imitation import TrainConfig, train
from mvla_rl.training.jobs import Job, run_jobs
from recipes.benchmark import commit
from recipes.evaluate import demo_seeds, write_episode_media

METHODS = ("memoryvla", "reactive")


def train_one(cfg: dict) -> dict:
    return train(TrainConfig(**cfg))


def evaluate_one(name: str, task: str, ecfg: EvalConfig, out: Path, trained: dict) -> dict:
    """Test ``name``'s final policy on the held-out seeds; write its first episode's video
    (and, with memory, the attention figure). A job of its own, so that the policy that
    finishes training first is tested while the other still trains."""
    policy = MemoryVLAPolicy.from_pretrained(out / name / "final", seed=0)
    policy.record_memory_attention(policy.memory is not None)
    r = evaluate_policy(policy, task, ecfg, demo_seeds(out / name / "final"))
    write_episode_media(r, policy, task, out, name)
    return {k: r[k] for k in ("success", "ci95", "episodes")} | {"train_minutes": trained["train_minutes"]}


@hydra.main(config_path="configs", config_name="demo", version_base="1.3")
def main(cfg: DictConfig) -> None:
    start = time.perf_counter()
    out = Path(cfg.out_dir)
    data = collect_demos(
        DemoConfig(
            tasks=[cfg.task],
            episodes=cfg.demo_episodes,
            image_size=cfg.image_size,
            out_dir=str(out / "demos"),
        ),
        progress=False,
    )
    train_cfg = OmegaConf.to_container(cfg.train, resolve=True)
    ecfg = EvalConfig(episodes=cfg.eval_episodes, num_envs=cfg.eval_envs, video_episodes=1)
    work: dict[str, Job] = {}
    for m in METHODS:
        run = {**train_cfg, "datasets": [str(data)], "policy": m, "out_dir": str(out / m), "progress": False}
        work[m] = Job(train_one, (run,))
        work[f"{m}/test"] = Job(evaluate_one, (m, cfg.task, ecfg, out), after=m, result_as="trained")
    results: dict[str, dict] = {}
    run_jobs(work, cfg.jobs, lambda name, result: results.__setitem__(name, result))
    command = shlex.join(["python", "recipes/demo.py", *sys.argv[1:]])  # what gave these figures
    report = {"commit": commit(), "command": command, "task": cfg.task, "episodes": cfg.eval_episodes}
    report["methods"] = {m: results[f"{m}/test"] for m in METHODS}
    report["minutes"] = (time.perf_counter() - start) / 60  # the whole demo: demos, training, tests
    write_json(out / "demo.json", report)

    def cell(m: str) -> str:
        r = report["methods"][m]
        lo, hi = r["ci95"]
        return f"{m} {100 * r['success']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"

    print(f"wrote {out / 'demo.json'}")
    print(f"demo: {cell('memoryvla')} vs {cell('reactive')} on {cfg.task} ({cfg.eval_episodes} episodes)")


if __name__ == "__main__":
    main()
