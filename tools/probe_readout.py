"""How readily is the cue read from what a memory task's cue frame writes?

    python tools/probe_readout.py checkpoint=RUN/best dataset=DEMOS

A memory task's cue is in view at each episode's first frame and decides the action at
its decision frame (``data.sampling.decision_frames``). On the policy's tokens of the
first frame (step mode, a fresh state: what the bank then stores), this reads the
decision's lateral action (``lateral_dim``) out in two ways, fitted on the first
``train_fraction`` of the episodes and scored on the rest by the mean absolute error:

- ``ridge``: a linear read-out of every perceptual token, of their mean and of the
  cognitive token (``mvla_rl.evaluation.probes.ridge_probe``): is the cue there at all?
- ``heads``: a fresh MLP of the policy's read-out heads' shape (``action.aux_weight``,
  ``action.foresight_weight``) on [every perceptual token; cognitive token], trained with
  AdamW at ``lr`` for ``steps`` steps on ``batches`` rows a step (the windows a training
  step holds: each has one cue frame), on the raw tokens and standardised per feature
  (``action.readout_norm``): can a head learn it as the training loss asks it to?

Writes ``out`` (JSON), with the guessing error (the training rows' median) beside them.
"""

from __future__ import annotations

import mvla_rl  # noqa: F401  (first: it sets MUJOCO_GL before torchrl imports mujoco)

# isort: split
import hydra
import torch
from omegaconf import DictConfig
from torch import Tensor, nn

from mvla_rl import MemoryVLAPolicy
from mvla_rl.data.atomic import write_json
from mvla_rl.data.sampling import decision_frames, episode_bounds
from mvla_rl.evaluation.probes import ridge_probe
from mvla_rl.training.imitation import BatchBuilder, FrameTable, policy_inputs


@torch.no_grad()
def first_frame_tokens(
    policy: MemoryVLAPolicy, build: BatchBuilder, frames: Tensor, at_once: int
) -> tuple[Tensor, Tensor]:
    """The tokens p [E, N, d_p], c [E, d_c] the policy computes at ``frames`` [E] (each an
    episode's first), from a fresh state."""
    ps, cs = [], []
    for chunk in frames.split(at_once):
        idx = chunk[:, None]
        td = policy_inputs(build(idx, torch.ones_like(idx, dtype=torch.bool)))[:, 0]
        td.update(policy.initial_state((len(chunk),)))
        p, c = policy.temporal_tokens(td)
        ps.append(p)
        cs.append(c)
    return torch.cat(ps), torch.cat(cs)


def head_error(
    x: Tensor,
    y: Tensor,
    n_train: int,
    hidden: int,
    batch: int,
    steps: int,
    lr: float,
    standardise: bool,
    seed: int,
) -> float:
    """Held-out mean absolute error of a fresh MLP (``hidden`` wide) regressing ``y`` [E]
    from ``x`` [E, F], trained on the first ``n_train`` rows, ``batch`` rows a step."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    if standardise:
        x = (x - x[:n_train].mean(0)) / x[:n_train].std(0).clamp(min=1e-6)
    head = nn.Sequential(nn.Linear(x.shape[1], hidden), nn.GELU(), nn.Linear(hidden, 1))
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=0.01)
    for _ in range(steps):
        rows = torch.randint(0, n_train, (batch,), generator=gen)
        loss = (head(x[rows]).squeeze(-1) - y[rows]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return float((head(x[n_train:]).squeeze(-1) - y[n_train:]).abs().mean())


def probe(cfg: DictConfig) -> dict:
    torch.manual_seed(cfg.seed)
    policy = MemoryVLAPolicy.from_pretrained(cfg.checkpoint).eval()
    table = FrameTable([cfg.dataset])
    decision = torch.nonzero(decision_frames(table.action, table.episode)).squeeze(-1)
    if len(decision) < 5:
        raise ValueError(
            f"{cfg.dataset} has {len(decision)} episodes with a decision frame (a hold, then a move): "
            "the probe needs 5 or more; collect more demos of a memory task"
        )
    first = episode_bounds(table.episode)[0][decision]
    y = table.action[decision, cfg.lateral_dim].float()
    n_train = int(cfg.train_fraction * len(y))
    with policy.stateless():
        p, c = first_frame_tokens(
            policy, BatchBuilder(table, policy.config, None), first, cfg.episodes_at_once
        )
    x = torch.cat([p.flatten(1), c], -1)
    heads = {
        f"{'standardised' if std else 'raw'}_batch{b}": head_error(
            x, y, n_train, c.shape[1], b, cfg.steps, cfg.lr, std, cfg.seed
        )
        for std in (False, True)
        for b in cfg.batches
    }
    return {
        "checkpoint": str(cfg.checkpoint),
        "dataset": str(cfg.dataset),
        "episodes": len(y),
        "train_episodes": n_train,
        "guess_error": float((y[n_train:] - y[:n_train].median()).abs().mean()),
        "ridge": {
            name: ridge_probe(feat, y[:, None], n_train)["error"]
            for name, feat in (("perceptual", p), ("perceptual_mean", p.mean(1)), ("cognitive", c))
        },
        "heads": heads,
        "steps": cfg.steps,
        "lr": cfg.lr,
        "token_spread": float(x[:n_train].std(0).mean()),  # per feature, across episodes
        "token_common": float(x[:n_train].mean(0).abs().mean()),
    }


@hydra.main(config_path="configs", config_name="probe_readout", version_base=None)
def main(cfg: DictConfig) -> None:
    report = probe(cfg)
    write_json(cfg.out, report)
    print(
        f"guess {report['guess_error']:.3f}  ridge "
        + "  ".join(f"{k} {v:.3f}" for k, v in report["ridge"].items())
    )
    print("heads " + "  ".join(f"{k} {v:.3f}" for k, v in report["heads"].items()))


if __name__ == "__main__":
    main()
