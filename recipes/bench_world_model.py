"""The adapted world model against copying the current frame, per task and image size.

    python recipes/bench_world_model.py                    # InterceptMedium, ConveyorPickMid at 32 and 64 px
    python recipes/bench_world_model.py image_sizes=[32]

For each size: collects demos of the tasks, adapts the world model on them (the policy's
default ``imagination.world_model``, reading the current and two past frames' latents) and
scores 4-step futures of held-out episodes: PSNR, SSIM and flow end-point error of the one
denoising step the policy uses, of full denoising, of copying the current frame, and of the
true future's latents decoded (the autoencoder's limit). Prints a table; writes JSON. A
rerun resumes each size's demos and adaptation from ``out_dir``.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from mvla_rl.config import WorldModelConfig
from mvla_rl.data import DemoConfig, collect_demos
from mvla_rl.data.atomic import write_json
from mvla_rl.training.world_model import PREDICTORS, WorldModelTrainConfig, adapt_world_model
from recipes.benchmark import commit


def rows(metrics: dict) -> dict[str, dict[str, dict[str, float]]]:
    """``{task: {predictor: {psnr, ssim, epe}}}`` of one adaptation's metrics."""
    keep = ("psnr", "ssim", "epe")
    return {
        task: {name: {k: m[name][k] for k in keep} for name in PREDICTORS}
        for task, m in metrics["per_task"].items()
    }


def markdown(sizes: dict[str, dict]) -> str:
    """One line per (size, task): the 1-step world model against copying the frame."""
    lines = [
        "| px | task | PSNR (dB) 1 step / copy | SSIM 1 step / copy | flow EPE (px) 1 step / copy |",
        "|---|---|---|---|---|",
    ]
    for px, r in sizes.items():
        for task, m in r["tasks"].items():
            w, c = m["world_model_1_step"], m["copy_current_frame"]
            lines.append(
                f"| {px} | {task} | {w['psnr']:.1f} / {c['psnr']:.1f} | {w['ssim']:.3f} / {c['ssim']:.3f} "
                f"| {w['epe']:.2f} / {c['epe']:.2f} |"
            )
    return "\n".join(lines)


@hydra.main(config_path="configs", config_name="bench_world_model", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out = Path(cfg.out_dir)
    adapt = OmegaConf.to_container(cfg.adapt, resolve=True)
    report: dict = {
        "commit": commit(),
        "command": shlex.join(["python", "recipes/bench_world_model.py", *sys.argv[1:]]),
    }
    report |= {"tasks": list(cfg.tasks), "episodes": cfg.episodes, "sizes": {}}
    for px in cfg.image_sizes:
        start = time.perf_counter()
        demos = collect_demos(
            DemoConfig(
                tasks=list(cfg.tasks),
                episodes=cfg.episodes,
                image_size=px,
                out_dir=str(out / f"demos_{px}px"),
            ),
            progress=False,
        )
        collect_minutes = (time.perf_counter() - start) / 60
        metrics = adapt_world_model(
            WorldModelTrainConfig(
                **adapt,
                dataset=str(demos),
                model=WorldModelConfig(),
                out_dir=str(out / f"world_model_{px}px"),
            )
        )
        report["sizes"][str(px)] = {
            "past_frames": metrics["past_frames"],
            "horizon": metrics["horizon"],
            "held_out_clips": metrics["held_out_clips"],
            "collect_minutes": collect_minutes,
            "train_minutes": metrics["train_minutes"],
            "tasks": rows(metrics),
        }
        write_json(Path(cfg.out), report)  # each size as it finishes
    print(markdown(report["sizes"]))
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
