"""Collect expert demonstrations into an on-disk TorchRL dataset (resumable).

    python recipes/collect_demos.py tasks=[ShellGameTouch,RememberColor3] episodes=50 workers=2

Rerunning the same command after a crash finishes the dataset without redoing or
duplicating episodes.
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from mvla_rl.data import DemoConfig, DemoDataset, collect_demos

OmegaConf.register_new_resolver(
    "join", lambda xs: "+".join(xs) if not isinstance(xs, str) else xs, replace=True
)


@hydra.main(config_path="configs", config_name="collect_demos", version_base="1.3")
def main(cfg: DictConfig) -> None:
    demo_cfg = DemoConfig(**OmegaConf.to_container(cfg, resolve=True))
    path = collect_demos(demo_cfg)
    ds = DemoDataset(path)
    rates = ", ".join(f"{t} {r:.0%}" for t, r in ds.card["expert_success"].items())
    print(f"{path}: {ds.card['num_episodes']} episodes, {len(ds)} frames; expert success: {rates}")


if __name__ == "__main__":
    main()
