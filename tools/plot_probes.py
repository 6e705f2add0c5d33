"""Memory-learning curves of training runs, from their ``probes.json`` (``train_imitation.py
probe_every=N``): the decision error against the guessing level, the attention on the first
frame's entries and the fusion gates, per run; prints each run's emergence step.

    python tools/plot_probes.py runs/a runs/b [--out probes.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load(run: Path) -> dict:
    file = run / "probes.json"
    if not file.exists():
        raise FileNotFoundError(f"{file} is missing: train with probe_every=N to write it")
    return json.loads(file.read_text())


def plot(runs: list[Path], out: Path) -> list[str]:
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    lines = []
    for run in runs:
        data = load(run)
        rows = data["rows"]
        steps = [r["step"] for r in rows]
        ratio = [r["decision_error"] / max(r["guess_error"], 1e-8) for r in rows]
        axes[0].plot(steps, ratio, marker="o", label=run.name)
        for key in sorted(k for k in rows[0] if k.startswith("attention_first/")):
            axes[1].plot(steps, [r[key] for r in rows], marker="o", label=f"{run.name} {key.split('/')[1]}")
        for key in sorted(k for k in rows[0] if k.startswith("gate/")):
            axes[2].plot(steps, [r[key] for r in rows], marker="o", label=f"{run.name} {key.split('/')[1]}")
        lines.append(f"{run}: memory emerged at step {data['emerged_step']}")
    titles = (
        "decision error / guessing error (lateral)",
        "attention on the first frame's entries",
        "fusion gate (retrieved share)",
    )
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title)
        ax.set_xlabel("training step")
        ax.legend(fontsize=7)
    axes[0].axhline(1.0, color="grey", lw=0.8, ls="--")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (out_dir of train_imitation.py)")
    parser.add_argument("--out", type=Path, default=Path("outputs/probes.png"))
    args = parser.parse_args()
    for line in plot(args.runs, args.out):
        print(line)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
