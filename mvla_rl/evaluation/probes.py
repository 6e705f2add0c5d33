"""Linear read-outs: is a quantity (the cue of a memory task) in a set of features?

A policy can only recall what its stored tokens carry. ``linear_probe`` fits a
multinomial logistic regression on some rows of features and scores it on the others;
``cue_labels`` gives what a memory task's layout cues (the quantity to read out).
"""

from __future__ import annotations

import torch
from torch import Tensor

import envs
from envs.base import TaskEnv


def cue_labels(task: str, seeds: list[int], image_size: int = 32) -> Tensor:
    """What each layout seed of ``task`` cues [len(seeds)]: the cued colour (palette index)
    of a RememberColor task, the ball's cup of the shell game, the hidden target otherwise."""
    env = TaskEnv(envs.task_class(task), image_size=image_size)
    labels = []
    for seed in seeds:
        env.reset(options={"episode_seed": int(seed)})
        t = env.sim.task
        labels.append(int(t.colors[t.target]) if hasattr(t, "colors") else int(t.target))
    env.close()
    return torch.tensor(labels)


def linear_probe(x: Tensor, y: Tensor, n_train: int, weight_decay: float = 1e-3) -> float:
    """Held-out accuracy of a multinomial logistic regression on ``x`` [N, ...] (flattened,
    standardised by the training rows' statistics) for labels ``y`` [N]: fitted by L-BFGS
    on the first ``n_train`` rows with an L2 penalty, scored on the rest."""
    if not 0 < n_train < len(y):
        raise ValueError(f"n_train must leave rows on both sides: {n_train} of {len(y)}")
    x = x.flatten(1).float()
    mean, std = x[:n_train].mean(0), x[:n_train].std(0) + 1e-6
    x = (x - mean) / std
    w = torch.zeros(x.shape[1], int(y.max()) + 1, requires_grad=True)
    b = torch.zeros(w.shape[1], requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=500, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        logits = x[:n_train] @ w + b
        loss = torch.nn.functional.cross_entropy(logits, y[:n_train]) + weight_decay * w.square().sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        opt.step(closure)
    with torch.no_grad():
        return float(((x[n_train:] @ w + b).argmax(-1) == y[n_train:]).float().mean())
