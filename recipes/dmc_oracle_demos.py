"""dm-control demonstrations end to end: train a stable-baselines3 SAC oracle on the
simulator state, check it on held-out seeds in the pixel env, then record its episodes
with pixels and the instruction as a demo dataset.

    python recipes/dmc_oracle_demos.py tasks=[reacher-easy,point_mass-easy] episodes=50

The oracle of a task is kept in ``oracle_dir/<task>.zip`` (delete it to retrain); the
dataset is written like ``collect_demos.py``'s (resumable), ready for
``train_imitation.py`` (use ``+overrides.action.action_dim=2``).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from mvla_rl.baselines.sb3_oracle import OracleExpert, train_oracle
from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from mvla_rl.data.atomic import write_json
from mvla_rl.evaluation.rollout import EvalConfig, evaluate_policy

OmegaConf.register_new_resolver(
    "join", lambda xs: "+".join(xs) if not isinstance(xs, str) else xs, replace=True
)


def sac_steps(oracle_steps: int | DictConfig, task: str) -> int:
    """A task's SAC budget: ``oracle_steps`` is one number for every task or one per task."""
    if isinstance(oracle_steps, int):
        return oracle_steps
    if task not in oracle_steps:
        raise KeyError(f"oracle_steps has no entry for {task!r}: add one or give a single number")
    return int(oracle_steps[task])


@hydra.main(config_path="configs", config_name="dmc_oracle_demos", version_base="1.3")
def main(cfg: DictConfig) -> None:
    oracle_dir = Path(cfg.oracle_dir)
    budgets = {task: sac_steps(cfg.oracle_steps, task) for task in cfg.tasks}  # fail before any training
    report = {}
    for task in cfg.tasks:
        path = oracle_dir / f"{task}.zip"
        if not path.exists():
            minutes, reward = cfg.oracle_minutes, cfg.oracle_reward
            train_oracle(task, budgets[task], path, minutes=minutes, seed=cfg.seed, reward=reward)
        r = evaluate_policy(
            OracleExpert(path),
            task,
            EvalConfig(episodes=cfg.eval_episodes, num_envs=cfg.eval_envs, video_episodes=0),
            image_size=cfg.image_size,
        )
        report[task] = {k: r[k] for k in ("success", "ci95", "episodes", "score")}
        print(f"{task:16s} SAC oracle success {r['success']:6.1%} on {r['episodes']} held-out episodes")
    write_json(oracle_dir / "oracle_eval.json", report)
    demo = DemoConfig(
        tasks=list(cfg.tasks),
        episodes=cfg.episodes,
        seed=cfg.seed,
        workers=cfg.workers,
        image_size=cfg.image_size,
        out_dir=cfg.out_dir,
        oracle_dir=str(oracle_dir),
    )
    ds = DemoDataset(collect_demos(demo))
    rates = ", ".join(f"{t} {v:.0%}" for t, v in ds.card["expert_success"].items())
    print(f"{ds.path}: {ds.card['num_episodes']} episodes, {len(ds)} frames; oracle success: {rates}")


if __name__ == "__main__":
    main()
