"""Does a policy learn where the named object is? The first move of PickPlace, on held-out episodes.

    python tools/diagnose_grounding.py dataset=DEMOS                  # the reactive preset vs a small CNN
    python tools/diagnose_grounding.py dataset=DEMOS colour=red       # one colour: localisation alone
    python tools/diagnose_grounding.py dataset=DEMOS +overrides.perception.instruction_film=true

At a PickPlace episode's first frame the tool is at the home pose and the expert's first
move is saturated: full speed toward the table and sideways toward the named cube, so
its sign on the lateral axis (x) says which side of the tool that cube lies on, and
nothing else in the frame does. Both learners see the first ``frames`` frames of every
episode but the last ``held_out`` and are scored on the held-out episodes' first frames
(side accuracy: 0.5 is guessing):

- ``policy``: a fresh policy of ``preset`` (+ ``overrides``) trained with its own loss
  on single frames (``batch`` a step), its first predicted action's x read every
  ``eval_every`` steps;
- ``reference``: a two-layer CNN whose first features are gated by an embedding of the
  named colour (early fusion of the instruction), trained to classify the side.

With ``colour`` set, only episodes that name that colour are used: the instruction is
then constant, so what is left is finding one colour's cube. Writes ``out`` (JSON).
"""

from __future__ import annotations

import mvla_rl  # noqa: F401  (first: it sets MUJOCO_GL before torchrl imports mujoco)

# isort: split
import time
from pathlib import Path

import hydra
import torch
import torch.nn.functional as F
from omegaconf import DictConfig, OmegaConf
from torch import Tensor, nn

from envs.tasks.pick import PickPlace
from mvla_rl.data.atomic import write_json
from mvla_rl.data.sampling import episode_bounds
from mvla_rl.keys import CHUNK_KEY
from mvla_rl.training.imitation import BatchBuilder, FrameTable, policy_for, policy_inputs

COLOURS = PickPlace.COLORS


def named_colour(text: str) -> int:
    """The index in ``COLOURS`` of the colour an instruction names."""
    for k, c in enumerate(COLOURS):
        if f" {c} " in f" {text} ":
            return k
    raise ValueError(f"the instruction {text!r} names none of {COLOURS}: is this a PickPlace dataset?")


class ColourGatedCNN(nn.Module):
    """uint8 frames [B, 3, H, W] + colour index [B] -> the side logit [B]: conv, gated
    per channel by the colour's embedding, conv, 4x4 max-pool, MLP."""

    def __init__(self, size: int, width: int = 32):
        super().__init__()
        self.embed = nn.Embedding(len(COLOURS), width)
        self.conv1 = nn.Conv2d(3, width, 3, padding=1)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1)
        self.head = nn.Sequential(nn.Linear(width * (size // 4) ** 2, 64), nn.ReLU(), nn.Linear(64, 1))

    def forward(self, frames: Tensor, colour: Tensor) -> Tensor:
        h = F.relu(self.conv1(frames.float() / 255.0)) * self.embed(colour)[:, :, None, None]
        h = F.max_pool2d(F.relu(self.conv2(h)), 4)
        return self.head(h.flatten(1)).squeeze(-1)


def rows_of(cfg: DictConfig, table: FrameTable) -> tuple[Tensor, Tensor]:
    """The training frames (the first ``frames`` of each training episode) and the held-out
    episodes' first frames, as table indices."""
    if "PickPlace" not in table.tasks or len(table.tasks) != 1:
        raise ValueError(f"{cfg.dataset} holds {table.tasks}: this probe reads PickPlace demos only")
    starts, ends = episode_bounds(table.episode)
    first = torch.unique(starts)
    if cfg.colour is not None:
        if cfg.colour not in COLOURS:
            raise ValueError(f"colour={cfg.colour!r}: choose one of {COLOURS}")
        first = first[
            torch.tensor([named_colour(table.text[int(i)]) == COLOURS.index(cfg.colour) for i in first])
        ]
    if not 0 < cfg.held_out < len(first):
        raise ValueError(f"held_out={cfg.held_out} must leave training episodes: there are {len(first)}")
    train_first, held = first[: -cfg.held_out], first[-cfg.held_out :]
    train = torch.cat([train_first + k for k in range(cfg.frames)])
    return train[train <= ends[train]], held


def side_accuracy(predicted_x: Tensor, true_x: Tensor) -> float:
    return float(((predicted_x > 0) == (true_x > 0)).float().mean())


def policy_curve(cfg: DictConfig, table: FrameTable, train: Tensor, held: Tensor) -> list[dict]:
    torch.manual_seed(cfg.seed)
    policy = policy_for(table, cfg.preset, OmegaConf.to_container(cfg.overrides, resolve=True))
    policy.seed = cfg.seed  # DDIM from a fixed noise sample when measuring
    build = BatchBuilder(table, policy.config, None)
    held_rows = build(held[:, None], torch.ones(len(held), 1, dtype=torch.bool))
    true_x = held_rows[CHUNK_KEY][:, 0, 0, 0]
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr)
    curve, t0 = [], time.perf_counter()
    for step in range(1, cfg.steps + 1):
        policy.train()
        pick = train[torch.randint(0, len(train), (cfg.batch,))]
        loss, _ = policy.loss(build(pick[:, None], torch.ones(cfg.batch, 1, dtype=torch.bool)))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        if step % cfg.eval_every == 0:
            policy.eval()
            with torch.no_grad():  # single frames, each from a fresh state
                rows = policy_inputs(held_rows[:, 0])
                x = policy(rows.update(policy.initial_state(rows.batch_size)))[CHUNK_KEY][:, 0, 0]
            curve.append({"step": step, "loss": loss.item(), "side_accuracy": side_accuracy(x, true_x)})
            print(
                f"policy step {step:5d}  loss {loss.item():.4f}  held-out side accuracy "
                f"{curve[-1]['side_accuracy']:.2f}  ({time.perf_counter() - t0:.0f} s)",
                flush=True,
            )
    return curve


def reference_curve(cfg: DictConfig, table: FrameTable, train: Tensor, held: Tensor) -> list[dict]:
    torch.manual_seed(cfg.seed)
    colour = torch.tensor([named_colour(t) for t in table.text])
    side = (table.action[:, 0] > 0).float()
    net = ColourGatedCNN(table.image_size)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    curve = []
    for step in range(1, cfg.steps + 1):
        pick = train[torch.randint(0, len(train), (cfg.batch,))]
        loss = F.binary_cross_entropy_with_logits(net(table.image[pick], colour[pick]), side[pick])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % cfg.eval_every == 0:
            with torch.no_grad():
                logit = net(table.image[held], colour[held])
            curve.append(
                {"step": step, "loss": loss.item(), "side_accuracy": side_accuracy(logit, side[held] - 0.5)}
            )
            print(
                f"reference step {step:5d}  held-out side accuracy {curve[-1]['side_accuracy']:.2f}",
                flush=True,
            )
    return curve


@hydra.main(config_path="configs", config_name="diagnose_grounding", version_base="1.3")
def main(cfg: DictConfig) -> None:
    table = FrameTable([cfg.dataset])
    train, held = rows_of(cfg, table)
    report = {
        "dataset": cfg.dataset,
        "preset": cfg.preset,
        "overrides": OmegaConf.to_container(cfg.overrides, resolve=True),
        "colour": cfg.colour,
        "train_frames": len(train),
        "held_out_episodes": len(held),
        "steps": cfg.steps,
        "batch": cfg.batch,
        "reference": reference_curve(cfg, table, train, held),
        "policy": policy_curve(cfg, table, train, held),
    }
    write_json(Path(cfg.out), report)
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
