"""Latent imagination (MemoryVLA++, paper Sec. III-D): imagination former and memory-guided
integration. The world model that produces the latent tokens comes with issue 4."""

from mvla_rl.imagination.former import ImaginationFormer
from mvla_rl.imagination.integration import MemoryGuidedIntegration

__all__ = ["ImaginationFormer", "MemoryGuidedIntegration"]
