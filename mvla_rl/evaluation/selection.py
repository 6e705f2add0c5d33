"""Choosing a trained policy's execution on validation seeds.

How chunks become actions (the action ensemble's K, open loop, ...) changes no weight,
yet it decides part of what the past does to the action: an ensemble of K chunks averages
in K - 1 chunks planned on earlier frames, a memory outside the network. So it is a
setting of the checkpoint, chosen as the best checkpoint is: by success on validation
seeds (neither demo nor test seeds), never on the test episodes.
"""

from __future__ import annotations

from pathlib import Path

from mvla_rl.evaluation.rollout import VALIDATION_SEED, EvalConfig, evaluate_policy
from mvla_rl.policy import MemoryVLAPolicy


def validation_success(
    policy: MemoryVLAPolicy, tasks: list[str], episodes: int, num_envs: int, demo_seeds: set[int]
) -> float:
    """Mean success over ``tasks`` on the first ``episodes`` validation seeds of each,
    sampled as the test is (DDIM from noise seed 0). Computed from the success count, so
    that equal counts give the same float (a tie is a tie)."""
    ecfg = EvalConfig(
        episodes=episodes, num_envs=min(num_envs, episodes), seed=VALIDATION_SEED, video_episodes=0
    )
    seed, policy.seed = policy.seed, 0
    try:
        wins = [
            round(evaluate_policy(policy, task, ecfg, demo_seeds)["success"] * episodes) for task in tasks
        ]
    finally:
        policy.seed = seed
    return sum(wins) / (episodes * len(tasks))


def select_execution(
    directory: str | Path,
    tasks: list[str],
    candidates: list[dict[str, dict]],
    episodes: int,
    num_envs: int,
    demo_seeds: set[int],
) -> dict:
    """The checkpoint at ``directory`` loaded with each of ``candidates`` (config overrides
    that keep the weights, ``{}`` for its own settings) and validated; returns
    ``{"candidates", "episodes", "validation": [mean success per candidate], "chosen"}``,
    ``chosen`` the first of the best (so a tie keeps the earlier candidate)."""
    if not candidates:
        raise ValueError("select_execution needs at least one candidate ({} for the checkpoint's own)")
    rates = [
        validation_success(
            MemoryVLAPolicy.from_pretrained(directory, config_overrides=c),
            tasks,
            episodes,
            num_envs,
            demo_seeds,
        )
        for c in candidates
    ]
    best = max(range(len(rates)), key=lambda i: (rates[i], -i))
    return {"candidates": candidates, "episodes": episodes, "validation": rates, "chosen": candidates[best]}
