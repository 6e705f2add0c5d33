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


def save_attention_figure(records: list[dict], path: str | Path, streams: tuple[str, ...]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    streams = tuple(s for s in streams if s in records[0])
    fig, axes = plt.subplots(len(streams), 2, figsize=(9, 3.6 * len(streams)), squeeze=False)
    for row, s in enumerate(streams):
        att, slots = attention_maps(records, s)
        a = axes[row, 0].imshow(att, aspect="auto", cmap="viridis", origin="lower")
        axes[row, 0].set(
            xlabel="episode step of the memory entry",
            ylabel="current step",
            title=f"{s}: retrieval attention",
        )
        fig.colorbar(a, ax=axes[row, 0])
        b = axes[row, 1].imshow(slots, aspect="auto", cmap="magma", origin="lower")
        axes[row, 1].set(
            xlabel="bank slot", ylabel="current step", title=f"{s}: entry timesteps (consolidation)"
        )
        fig.colorbar(b, ax=axes[row, 1])
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path
