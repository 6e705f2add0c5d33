"""The diffusion action expert, action normalisation and chunk execution."""

from mvla_rl.action.diffusion import DiffusionActionExpert
from mvla_rl.action.execution import ChunkExecutor, MacroAction
from mvla_rl.action.normalizer import ActionNormalizer

__all__ = ["ActionNormalizer", "ChunkExecutor", "DiffusionActionExpert", "MacroAction"]
