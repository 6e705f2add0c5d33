"""Episode layout seeds: which layouts demos, validation and tests play, kept apart.

A dataset made with seed ``s`` plays ``episode_seed(s, task, i)``; tests play
``held_out_seeds(task, n)`` (from ``HELD_OUT_SEED``), validation (the best checkpoint,
the execution) ``held_out_seeds(task, n, VALIDATION_SEED)``: neither is ever a demo seed.
"""

from __future__ import annotations

import zlib

import numpy as np

HELD_OUT_SEED = 1_000_003  # evaluation seeds: episode_seed(HELD_OUT_SEED, task, i), never a demo seed
VALIDATION_SEED = 2_000_003  # validation (the best checkpoint, the execution): neither demo nor test seeds


def episode_seed(seed: int, task: str, index: int) -> int:
    """The layout seed of episode ``index`` of ``task`` in a set of episodes made with ``seed``."""
    return int(np.random.SeedSequence([seed, zlib.crc32(task.encode()), index]).generate_state(1)[0])


def held_out_seeds(task: str, episodes: int, seed: int = HELD_OUT_SEED, exclude: set[int] | None = None):
    """The layout seeds of ``episodes`` evaluation episodes; an error if any is in ``exclude``
    (a policy's demo seeds)."""
    seeds = [episode_seed(seed, task, i) for i in range(episodes)]
    clash = set(seeds) & (exclude or set())
    if clash:
        raise ValueError(f"evaluation seeds {sorted(clash)[:3]} are demo seeds: choose another eval seed")
    return seeds
