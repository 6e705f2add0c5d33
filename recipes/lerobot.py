"""LeRobot datasets in and out of the project's demo format (local files only).

python recipes/lerobot.py direction=export source=data/demos/ShellGameTouch_s0_n50 out=data/lerobot_shell
python recipes/lerobot.py direction=import source=path/to/lerobot_dataset out=data/imported camera=image
python recipes/train_imitation.py datasets=[data/imported] ...
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from mvla_rl.data.lerobot import export_lerobot, import_lerobot

DIRECTIONS = ("import", "export")


@hydra.main(config_path="configs", config_name="lerobot", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.direction not in DIRECTIONS:
        raise SystemExit(f"direction must be one of {DIRECTIONS}, got {cfg.direction!r}")
    if not cfg.source or not cfg.out:
        raise SystemExit("give source=<dataset directory> and out=<new directory>")
    if cfg.direction == "export":
        path = export_lerobot(cfg.source, cfg.out, version=cfg.version, fps=cfg.fps)
    else:
        path = import_lerobot(cfg.source, cfg.out, task=cfg.task, camera=cfg.camera)
    print(f"{cfg.direction}ed {cfg.source} -> {path}")


if __name__ == "__main__":
    main()
