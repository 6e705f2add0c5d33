"""The memory-attention figure (the paper's Fig. 9) from an evaluated episode.

Input: the per-step ``("vla_features", "memory_attention")`` records the policy writes
with ``record_attention=True`` (through the TensorDict, like any other output): for
each step, each stream's attention mass per bank slot [L], the slots' timesteps and
validity. Left panel per stream: attention at each step (rows) over the *episode steps*
the entries hold (columns); right: the bank's entry timesteps per slot as it fills and
consolidates.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def attention_maps(records: list[dict], stream: str) -> tuple[np.ndarray, np.ndarray]:
    """(attention [T, T] over past episode steps, slot timesteps [T, L] with NaN for empty)."""
    t_len = len(records)
    att = np.zeros((t_len, t_len))
    slots = np.full((t_len, len(np.asarray(records[0][stream]))), np.nan)
    for t, r in enumerate(records):
        w = np.asarray(r[stream], dtype=float)
        times = np.asarray(r[f"{stream}_time"], dtype=float)
        valid = np.asarray(r[f"{stream}_valid"], dtype=bool)
        slots[t, valid] = times[valid]
        for weight, when in zip(w[valid], times[valid], strict=True):
            att[t, min(int(when), t_len - 1)] += weight
    return att, slots


def cue_steps(task: str, seed: int) -> int | None:
    """How many opening steps of the episode with layout ``seed`` show a memory task's cue
    (None for a task without one)."""
    import envs
    from envs.base import TaskSim

    if envs.is_dmc(task):
        return None
    sim = TaskSim(envs.task_class(task))
    sim.reset(seed)
    return getattr(sim.task, "cue_len", None)


def save_attention_figure(
    records: list[dict],
    path: str | Path,
    streams: tuple[str, ...],
    title: str = "",
    cue: int | None = None,
) -> Path:
    """The figure: per stream, the attention over past episode steps and the bank's entry
    timesteps per slot. ``title`` heads it (the task, the episode, its outcome); ``cue``
    shades the opening steps that showed the cue."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    streams = tuple(s for s in streams if s in records[0])
    fig, axes = plt.subplots(len(streams), 2, figsize=(9, 3.6 * len(streams) + 0.4), squeeze=False)
    for row, s in enumerate(streams):
        att, slots = attention_maps(records, s)
        a = axes[row, 0].imshow(att, aspect="auto", cmap="viridis", origin="lower")
        axes[row, 0].set(
            xlabel="episode step of the memory entry",
            ylabel="current step",
            title=f"{s}: retrieval attention",
        )
        if cue:
            axes[row, 0].axvspan(-0.5, cue - 0.5, color="white", alpha=0.25, lw=0)
            axes[row, 0].text(
                cue / 2 - 0.5,
                0.98,
                "cue",
                transform=axes[row, 0].get_xaxis_transform(),
                ha="center",
                va="top",
                color="white",
                fontsize=8,
            )
        fig.colorbar(a, ax=axes[row, 0])
        b = axes[row, 1].imshow(slots, aspect="auto", cmap="magma", origin="lower")
        axes[row, 1].set(
            xlabel="bank slot", ylabel="current step", title=f"{s}: entry timesteps (consolidation)"
        )
        fig.colorbar(b, ax=axes[row, 1], label="episode step held")
        for ax in axes[row]:
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path
