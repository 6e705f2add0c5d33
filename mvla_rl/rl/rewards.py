"""The RL fine-tuning reward of a collected batch.

``success`` is 1 on the transition into success and 0 elsewhere, read from the ``success``
flag rather than the env's ``reward``: in our suite the two agree, but a dm-control task
keeps its own reward, which can be dense. point_mass-easy's pays for every step near the
target, so with success ending the episode, maximising it teaches the policy to hover
next to the target instead of entering it. ``env`` is the env's own reward; ``score`` the
step-wise score's gain / 100; ``shaped`` success plus that gain.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

REWARDS = ("success", "env", "score", "shaped")


def rl_reward(batch: TensorDictBase, kind: str) -> torch.Tensor:
    """The reward [*B, 1] (float) of a collector batch [*B] for ``kind`` in ``REWARDS``."""
    if kind not in REWARDS:
        raise ValueError(f"unknown reward {kind!r}: use one of {REWARDS}")
    env_reward = batch["next", "reward"]
    if kind == "env":
        return env_reward
    success = batch["next", "success"].to(env_reward.dtype)
    if kind == "success":
        return success
    if "score" not in batch.keys():
        raise KeyError(f"the {kind} reward needs 'score' in the observation")
    gain = (batch["next", "score"] - batch["score"]).to(env_reward.dtype) / 100.0
    return gain if kind == "score" else success + gain
