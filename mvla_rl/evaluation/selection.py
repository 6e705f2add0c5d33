"""Choosing a trained policy's execution on validation seeds.

How chunks become actions (the action ensemble's K, open loop, ...) changes no weight,
yet it decides part of what the past does to the action: an ensemble of K chunks averages
in K - 1 chunks planned on earlier frames, a memory outside the network. So it is a
setting of the checkpoint, chosen as the best checkpoint is: by success on validation
seeds (neither demo nor test seeds), never on the test episodes. The two are chosen
together: a run's ``best/`` was kept by validating with its own execution during
training, so tested with another, its ``final/`` may validate better.
"""

from __future__ import annotations

import filecmp
from pathlib import Path

from mvla_rl.evaluation.rollout import EvalConfig, evaluate_policy
from mvla_rl.policy import WEIGHTS_FILE, MemoryVLAPolicy
from mvla_rl.seeds import VALIDATION_SEED


def validation_results(
    policy: MemoryVLAPolicy, task: str, episodes: int, num_envs: int, demo_seeds: set[int]
) -> dict:
    """``evaluate_policy`` on the first ``episodes`` validation seeds of ``task``, sampled
    as the test is (DDIM from noise seed 0)."""
    ecfg = EvalConfig(
        episodes=episodes, num_envs=min(num_envs, episodes), seed=VALIDATION_SEED, video_episodes=0
    )
    seed, policy.seed = policy.seed, 0
    try:
        return evaluate_policy(policy, task, ecfg, demo_seeds)
    finally:
        policy.seed = seed


def validation_success(
    policy: MemoryVLAPolicy, tasks: list[str], episodes: int, num_envs: int, demo_seeds: set[int]
) -> float:
    """Mean success over ``tasks`` on the first ``episodes`` validation seeds of each
    (``validation_results``). Computed from the success count, so that equal counts give
    the same float (a tie is a tie)."""
    wins = [
        round(validation_results(policy, task, episodes, num_envs, demo_seeds)["success"] * episodes)
        for task in tasks
    ]
    return sum(wins) / (episodes * len(tasks))


def select_execution(
    checkpoints: dict[str, Path],
    tasks: list[str],
    candidates: list[dict[str, dict]],
    episodes: int,
    num_envs: int,
    demo_seeds: set[int],
) -> dict:
    """Each of ``checkpoints`` (name -> directory, e.g. a run's ``best/`` and ``final/``)
    loaded with each of ``candidates`` (config overrides that keep the weights, ``{}`` for
    its own settings) and validated. Returns ``{"candidates", "checkpoints", "episodes",
    "validation": {name: [mean success per candidate]}, "checkpoint", "chosen"}``: the
    first of the best pairs in that order (so a tie keeps the earlier checkpoint, then the
    earlier candidate). A checkpoint whose weights are byte for byte an earlier one's (a
    ``best/`` saved at the last validation) takes that one's rates, not validated again."""
    if not candidates or not checkpoints:
        raise ValueError("select_execution needs a checkpoint and a candidate ({} for the checkpoint's own)")
    validation: dict[str, list[float]] = {}
    for name, directory in checkpoints.items():
        same = next((n for n in validation if same_weights(checkpoints[n], directory)), None)
        validation[name] = (
            list(validation[same])
            if same is not None
            else [
                validation_success(
                    MemoryVLAPolicy.from_pretrained(directory, config_overrides=c),
                    tasks,
                    episodes,
                    num_envs,
                    demo_seeds,
                )
                for c in candidates
            ]
        )
    pairs = [(rate, name, i) for name, rates in validation.items() for i, rate in enumerate(rates)]
    _, name, i = max(pairs, key=lambda p: p[0])  # max keeps the first of equals
    return {
        "candidates": candidates,
        "checkpoints": list(checkpoints),
        "episodes": episodes,
        "validation": validation,
        "checkpoint": name,
        "chosen": candidates[i],
    }


def same_weights(a: Path, b: Path) -> bool:
    """Whether two checkpoint directories hold byte-identical weights."""
    return filecmp.cmp(Path(a) / WEIGHTS_FILE, Path(b) / WEIGHTS_FILE, shallow=False)
