"""Latent imagination (MemoryVLA++, paper Sec. III-D): the world model (``world_model``),
its denoising pipeline and partial-denoising features (``pipeline``), the FPN
(``features``), the imagination former and memory-guided integration; ``module`` wires
them into the policy's step."""

from mvla_rl.config import WorldModelConfig
from mvla_rl.imagination.features import FeaturePyramid
from mvla_rl.imagination.former import ImaginationFormer
from mvla_rl.imagination.integration import MemoryGuidedIntegration
from mvla_rl.imagination.pipeline import WorldModelPipeline
from mvla_rl.imagination.world_model import LatentVideoWorldModel

__all__ = [
    "FeaturePyramid",
    "ImaginationFormer",
    "LatentVideoWorldModel",
    "MemoryGuidedIntegration",
    "WorldModelConfig",
    "WorldModelPipeline",
]
