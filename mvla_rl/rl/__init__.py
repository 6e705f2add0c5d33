"""RL fine-tuning of the diffusion action expert (DPPO-style PPO)."""

from mvla_rl.rl.dppo import (
    DPPO_CHAIN_KEY,
    DPPO_TOKENS_KEY,
    DPPOActor,
    DPPOConfig,
    DPPOLoss,
    ValueHead,
    chain_log_prob,
    sample_chain,
)
from mvla_rl.rl.rewards import REWARDS, rl_reward

__all__ = [
    "DPPO_CHAIN_KEY",
    "REWARDS",
    "DPPO_TOKENS_KEY",
    "DPPOActor",
    "DPPOConfig",
    "DPPOLoss",
    "ValueHead",
    "chain_log_prob",
    "rl_reward",
    "sample_chain",
]
