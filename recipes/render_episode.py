"""Render one expert episode of a task to mp4 / GIF (and optionally a PNG strip).

python recipes/render_episode.py task=PickPlace seed=3 out=videos/pick.gif strip=docs/pick.png
"""

from __future__ import annotations

import hydra
import torch
from omegaconf import DictConfig
from tensordict import TensorDict

import envs
from mvla_rl.evaluation.video import frame_strip, write_png, write_video


def expert_frames(task: str, seed: int, image_size: int) -> tuple[torch.Tensor, bool]:
    """Frames [T + 1, H, W, 3] of the expert's episode with layout seed ``seed``."""
    env = envs.make(task, image_size=image_size)
    start = env.reset(TensorDict({envs.SEED_KEY: torch.tensor(seed)}, []))
    traj = env.rollout(
        envs.task_class(task).max_steps, envs.make_expert(task), auto_reset=False, tensordict=start
    )
    images = torch.cat([traj["observation", "image"][:1], traj["next", "observation", "image"]])
    env.close()
    return images.permute(0, 2, 3, 1).numpy(), bool(traj["next", "success"].any())


@hydra.main(config_path="configs", config_name="render_episode", version_base="1.3")
def main(cfg: DictConfig) -> None:
    frames, success = expert_frames(cfg.task, cfg.seed, cfg.image_size)
    path = write_video(frames, cfg.out, fps=cfg.fps)
    print(f"{path}: {len(frames)} frames, expert success={success}")
    if cfg.strip:
        print(write_png(frame_strip(frames, cfg.strip_frames), cfg.strip))


if __name__ == "__main__":
    main()
