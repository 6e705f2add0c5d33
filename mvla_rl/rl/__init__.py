"""RL fine-tuning of the diffusion action expert (DPPO-style PPO)."""

from mvla_rl.rl.dppo import (
    CHAIN_KEY,
    TOKENS_KEY,
    DPPOConfig,
    DPPOLoss,
    ValueHead,
    chain_log_prob,
    sample_chain,
)

__all__ = ["CHAIN_KEY", "TOKENS_KEY", "DPPOConfig", "DPPOLoss", "ValueHead", "chain_log_prob", "sample_chain"]
