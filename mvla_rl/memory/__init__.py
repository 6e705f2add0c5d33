"""The perceptual-cognitive memory bank (PCMB): bank ops, retrieval, the recurrent module."""

from mvla_rl.memory.module import PerceptualCognitiveMemory

__all__ = ["PerceptualCognitiveMemory"]
