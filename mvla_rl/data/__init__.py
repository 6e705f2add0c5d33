"""On-disk demonstration datasets and their samplers."""

from mvla_rl.data.demos import DemoConfig, DemoDataset, collect_demos, episode_seed

__all__ = ["DemoConfig", "DemoDataset", "collect_demos", "episode_seed"]
