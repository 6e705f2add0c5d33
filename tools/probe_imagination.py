"""What does imagination carry? Linear read-outs of a moving object's future position.

    python tools/probe_imagination.py checkpoint=RUN/best dataset=DEMOS task=InterceptMedium

On the demo episodes of ``task`` (a dynamic task: its privileged state has a moving
object's position, ``ball_pos`` or ``obj_pos``), each replayed from its start as in
training, a ridge regression reads the object's position k steps ahead (k in
``horizons``; privileged state, used by the probe only) out of each token set of every
frame: (a) the current perceptual tokens p, (b) the memory-augmented p~, (c) the
imagination latents z_img, (d) the integrated p_bar; and, for MemoryVLA++, the world
model's input (the last P+1 frames' latents) and its UNet features, which z_img is made
of. Fitted on the first ``train_fraction`` of the episodes (its penalty chosen on the last
fifth of them), scored on the rest; the error is the mean distance in metres. Two
references beside them: the position now (an object that stands still) and a read-out
from the privileged position and velocity now (what one frame's state gives at best).
If (c) predicts the future no better than (a) and (b), imagination does not deliver it:
the UNet features no better than their input, the world model; z_img worse than the
features, the FPN and former. Writes ``out`` (JSON) and ``figure`` (PNG).
"""

from __future__ import annotations

from pathlib import Path

import mvla_rl  # noqa: F401  (first: it sets MUJOCO_GL before torchrl imports mujoco)

# isort: split
import hydra
import matplotlib
import torch
from omegaconf import DictConfig
from torch import Tensor

import envs
from mvla_rl import MemoryVLAPolicy
from mvla_rl.data import DemoDataset
from mvla_rl.data.atomic import write_json
from mvla_rl.data.sampling import episode_bounds
from mvla_rl.evaluation.probes import episode_tokens, ridge_probe
from mvla_rl.training.imitation import BatchBuilder, FrameTable

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def position_field(task: str, field: str | None) -> tuple[str, str | None]:
    """The privileged fields of the moving object's position and velocity (``<name>_pos``,
    ``<name>_vel``): ``field`` if given, else the task's first ``*_pos`` field."""
    fields = envs.task_class(task).layout().fields
    if field is None:
        found = [f for f in fields if f.endswith("_pos")]
        if not found:
            raise ValueError(f"{task} has no moving object: no '*_pos' field in {list(fields)}")
        field = found[0]
    if field not in fields:
        raise ValueError(f"{task} has no privileged field {field!r}: it has {list(fields)}")
    velocity = field.removesuffix("_pos") + "_vel"
    return field, velocity if velocity in fields else None


def tokens_by_episode(
    policy: MemoryVLAPolicy, table: FrameTable, frames: Tensor, episodes_at_once: int
) -> tuple[dict[str, Tensor], Tensor]:
    """``episode_tokens`` of the episodes of ``frames`` (table indices), a few at a time:
    the token sets [F, ...] and the frames' indices [F] in the same order."""
    starts, ends = episode_bounds(table.episode)
    firsts = torch.unique(starts[frames])
    build = BatchBuilder(table, policy.config, None)
    parts: dict[str, list[Tensor]] = {}
    for i in range(0, len(firsts), episodes_at_once):
        s = firsts[i : i + episodes_at_once]
        for k, v in episode_tokens(policy, build, s, ends[s]).items():
            parts.setdefault(k, []).append(v)
    index = torch.cat([torch.arange(int(a), int(ends[a]) + 1) for a in firsts])
    return {k: torch.cat(v) for k, v in parts.items()}, index


def probe(cfg: DictConfig) -> dict:
    table = FrameTable([cfg.dataset])
    if cfg.task not in table.tasks:
        raise ValueError(f"{cfg.dataset} has no {cfg.task} episodes: it has {table.tasks}")
    pos_field, vel_field = position_field(cfg.task, cfg.field)
    layout = envs.task_class(cfg.task).layout()
    privileged = DemoDataset(cfg.dataset).frames["privileged"]
    position = layout.get(privileged, pos_field).float()
    policy = MemoryVLAPolicy.from_pretrained(cfg.checkpoint, seed=cfg.seed)
    ours = torch.nonzero(table.task == table.tasks.index(cfg.task)).squeeze(-1)
    episodes = torch.unique(table.episode[ours])[: cfg.episodes]
    n_train_episodes = int(cfg.train_fraction * len(episodes))
    if not 0 < n_train_episodes < len(episodes):
        raise ValueError(
            f"train_fraction={cfg.train_fraction} of {len(episodes)} episodes leaves none on one side"
        )
    chosen = ours[torch.isin(table.episode[ours], episodes)]
    tokens, index = tokens_by_episode(policy, table, chosen, cfg.episodes_at_once)
    _, ends = episode_bounds(table.episode)
    train_episode = torch.isin(table.episode[index], episodes[:n_train_episodes])
    state = (
        None if vel_field is None else torch.cat([position, layout.get(privileged, vel_field).float()], -1)
    )
    references = ["position_now"] + ([] if state is None else ["state_now"])
    error: dict[str, list[float]] = {k: [] for k in [*tokens, *references]}
    counts = []
    for k in cfg.horizons:
        ahead = index + k
        rows = ahead <= ends[index]  # the frame k steps ahead is in the same episode
        order = torch.cat(
            [torch.nonzero(rows & train_episode), torch.nonzero(rows & ~train_episode)]
        ).squeeze(-1)
        n_train = int((rows & train_episode).sum())
        target = position[ahead[order]]
        counts.append([n_train, len(order) - n_train])
        for name, x in tokens.items():
            error[name].append(ridge_probe(x[order], target, n_train)["error"])
        error["position_now"].append(float((position[index[order]] - target)[n_train:].norm(dim=-1).mean()))
        if state is not None:
            error["state_now"].append(ridge_probe(state[index[order]], target, n_train)["error"])
        print(f"k={k}: " + ", ".join(f"{n} {error[n][-1] * 100:.2f} cm" for n in error))
    report = {
        "checkpoint": cfg.checkpoint,
        "dataset": cfg.dataset,
        "task": cfg.task,
        "field": pos_field,
        "train_episodes": n_train_episodes,
        "held_out_episodes": len(episodes) - n_train_episodes,
        "horizons": list(cfg.horizons),
        "rows": counts,  # per horizon: [fitted, scored] frames
        "error_m": error,
    }
    if "imagination" in error and 4 in cfg.horizons:
        at = list(cfg.horizons).index(4)
        report["imagination_vs_perceptual_at_4"] = error["imagination"][at] / max(
            error["perceptual"][at], 1e-12
        )
    return report


def plot(report: dict, out: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, values in report["error_m"].items():
        style = "--" if name in ("position_now", "state_now") else "-"
        ax.plot(report["horizons"], [v * 100 for v in values], style, marker="o", label=name)
    ax.set_xlabel("steps ahead (k)")
    ax.set_ylabel(f"held-out error of {report['field']} (cm)")
    ax.set_title(f"{report['task']}: linear read-out of the future position")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


@hydra.main(config_path="configs", config_name="probe_imagination", version_base="1.3")
def main(cfg: DictConfig) -> None:
    report = probe(cfg)
    write_json(Path(cfg.out), report)
    plot(report, Path(cfg.figure))
    print(f"wrote {cfg.out} and {cfg.figure}")


if __name__ == "__main__":
    main()
