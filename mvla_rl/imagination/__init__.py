"""Latent imagination (MemoryVLA++, paper Sec. III-D): the world model and its partial-
denoising features, the FPN, the imagination former and memory-guided integration.
Wiring into the policy (recurrent state, feature cache, presets) comes with issue 4."""

from mvla_rl.imagination.former import ImaginationFormer
from mvla_rl.imagination.integration import MemoryGuidedIntegration
from mvla_rl.imagination.world_model import FeaturePyramid, LatentVideoWorldModel, WorldModelConfig

__all__ = [
    "FeaturePyramid",
    "ImaginationFormer",
    "LatentVideoWorldModel",
    "MemoryGuidedIntegration",
    "WorldModelConfig",
]
