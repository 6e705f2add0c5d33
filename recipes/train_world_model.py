"""Adapt the latent video world model on demonstrations; report PSNR / SSIM / flow EPE on
held-out episodes beside the "copy the current frame" baseline; save a figure of true vs
imagined futures with 1 and with full denoising steps.

    python recipes/collect_demos.py tasks=[InterceptMedium,ConveyorPickMid] episodes=40 image_size=64 \
        out_dir=data/wm_moving64
    python recipes/train_world_model.py dataset=data/wm_moving64 out_dir=runs/world_model
    torchrun --nproc_per_node 2 recipes/train_world_model.py dataset=...   # data parallel

Rerunning the same command continues from ``out_dir/checkpoint.pt`` (``resume=false`` to
start over). MemoryVLA++ loads it with ``train_imitation.py world_model=.../checkpoint.pt``.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from mvla_rl.config import WorldModelConfig
from mvla_rl.training.world_model import PREDICTORS, WorldModelTrainConfig, adapt_world_model


def to_config(cfg: DictConfig) -> WorldModelTrainConfig:
    data = OmegaConf.to_container(cfg, resolve=True)
    return WorldModelTrainConfig(**{**data, "model": WorldModelConfig(**data.get("model", {}))})


@hydra.main(config_path="configs", config_name="train_world_model", version_base="1.3")
def main(cfg: DictConfig) -> None:
    metrics = adapt_world_model(to_config(cfg))
    if "rank" in metrics:
        return
    for task, values in [("all tasks", metrics), *metrics["per_task"].items()]:
        print(task)
        for name in PREDICTORS:
            m = values[name]
            print(f"  {name:20s} PSNR {m['psnr']:6.2f}  SSIM {m['ssim']:.3f}  flow EPE {m['epe']:.3f} px")
    print(
        f"{metrics['train_minutes']:.1f} min; wrote {cfg.out_dir}/metrics.json and "
        f"{cfg.out_dir}/imagined_futures.png (rows: true future, 1 step, full denoising)"
    )


if __name__ == "__main__":
    main()
