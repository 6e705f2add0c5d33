"""Train a policy by imitation on saved demo datasets (single- or multi-task).

    python recipes/collect_demos.py tasks=[ShellGameTouch] episodes=50
    python recipes/train_imitation.py datasets=[data/demos/ShellGameTouch_s0_n50] policy=memoryvla
    python recipes/train_imitation.py ... sampler=stream steps=4000 eval_every=500 eval_episodes=20
    python recipes/train_imitation.py ... policy=reactive policy.action.chunk=8   # any PolicyConfig field
    python recipes/train_imitation.py ... preset=gpu                                # one GPU
    python recipes/train_imitation.py ... preset=memory   # the arm that learns the memory (docs/findings.md)
    python recipes/train_imitation.py --help                                       # every field, with its doc

Rerunning the same command continues from ``out_dir/checkpoint.pt`` (``resume=false`` to
start over). The policy to use is ``out_dir/final`` (EMA weights; ``best`` too when
periodic evaluation is on): ``MemoryVLAPolicy.from_pretrained(...)``.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from mvla_rl.training.configs import register_imitation_configs, to_train_config
from mvla_rl.training.imitation import train

register_imitation_configs()


@hydra.main(config_path="configs/train_imitation", config_name="train_imitation", version_base="1.3")
def main(cfg: DictConfig) -> None:
    summary = train(to_train_config(cfg))
    print(
        f"{summary['policy']}: {summary['steps']} steps in {summary['train_minutes']:.1f} min on "
        f"{summary['frames']} frames of {summary['tasks']}; wrote {cfg.out_dir}/final"
    )


if __name__ == "__main__":
    main()
