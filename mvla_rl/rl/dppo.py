"""PPO for the diffusion action expert in the DPPO manner (Ren et al., 2024).

The sampler's last ``finetune_steps`` DDIM steps become a Gaussian policy:
``x_{k-1} ~ N(mu_theta(x_k, k), min_std^2)`` with ``mu`` the deterministic DDIM update
and ``min_std`` the floor on the exploration noise, so each step has an exact
log-probability; the earlier steps stay deterministic and run without gradient. A
rollout stores the chain of the fine-tuned steps under ``"dppo"``; the loss recomputes
its log-probability under the current weights from the same observation and the same
recurrent state (the memory bank and imagination latents are stored with the batch,
so the update sees exactly the memory the actions were taken with, without replaying
the episode). Only the executed part of the chunk (the first ``act_steps`` actions)
enters the log-probability: the other entries never reach the environment. PPO's ratio
is DPPO's: the log-ratio averaged over those entries (``log_ratio="mean"``), so that the
0.01 clip bounds the change per action entry; their joint ratio (``"sum"``) makes the
same clip act_steps x A times tighter (16 for 8 actions of 2 dimensions), so that
most samples are clipped.

Exploration is TorchRL's: ``DPPOActor(policy, cfg)`` wraps a policy; under
``set_exploration_type(ExplorationType.RANDOM)`` (a collector's default) it samples the
Gaussian chain and writes it, under ``DETERMINISTIC`` / ``MODE`` / ``MEAN`` it is the
policy's deterministic DDIM.

Keys under ``"dppo"`` ([*B] per env step): ``x`` and ``x_next`` [K, T, A] (the chain,
normalised action units), ``log_prob`` [K].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.objectives import LossModule

from mvla_rl.action.dit import KeysValues
from mvla_rl.keys import DPPO_CHAIN_KEY, DPPO_TOKENS_KEY
from mvla_rl.schema import check_types

LOG_RATIOS = ("mean", "sum")
_LOG_2PI = float(torch.log(torch.tensor(2 * torch.pi)))


@dataclass
class DPPOConfig:
    finetune_steps: int = 2  # the last K DDIM steps are the Gaussian policy
    min_std: float = 0.1  # exploration noise floor (normalised action units)
    act_steps: int = 1  # actions of a chunk executed per policy call (one MDP step, a macro action)
    clip_epsilon: float = 0.01  # as DPPO (state tasks); PPO's usual 0.1 is too wide for a denoising chain
    log_ratio: str = "mean"  # PPO's log-ratio over the executed entries: "mean" (DPPO) | "sum" (joint)
    critic_coef: float = 0.5
    bc_coef: float = 0.0  # weight of a behaviour-cloning regulariser on demo batches
    gamma: float = 0.99
    lmbda: float = 0.95

    def __post_init__(self):
        check_types(self)
        if self.log_ratio not in LOG_RATIOS:
            raise ValueError(f"dppo.log_ratio must be one of {LOG_RATIOS}, got {self.log_ratio!r}")


def _timesteps(expert) -> Tensor:
    if expert.sampler.num_inference_steps != expert.cfg.inference_steps:
        expert.sampler.set_timesteps(expert.cfg.inference_steps)
    return expert.sampler.timesteps


def _mean(expert, x: Tensor, tau: Tensor, kv: KeysValues, c: Tensor) -> Tensor:
    """The deterministic DDIM update of ``x`` at step ``tau`` (guided as at inference);
    ``kv``: the expert's ``model.perceptual_kv(p)``, once per chain."""
    t = torch.full((x.shape[0],), int(tau), device=x.device, dtype=torch.long)
    out = expert.predict(x, t, kv, c, expert.cfg.cfg_scale)
    return expert.sampler.step(out, tau, x, eta=0.0).prev_sample


def _gauss_log_prob(x: Tensor, mean: Tensor, std: float, act_steps: int) -> Tensor:
    """log N(x; mean, std^2 I) over the executed entries [..., :act_steps, :] -> [...]."""
    z = (x[..., :act_steps, :] - mean[..., :act_steps, :]) / std
    return (-0.5 * z.pow(2) - torch.log(torch.tensor(std)) - 0.5 * _LOG_2PI).sum((-1, -2))


def sample_chain(
    expert, p: Tensor, c: Tensor, cfg: DPPOConfig, generator: torch.Generator | None = None
) -> tuple[Tensor, TensorDict]:
    """Sample a chunk (normalised, clamped to [-1, 1]) and the chain of its fine-tuned steps."""
    steps = _timesteps(expert)
    k = cfg.finetune_steps
    if not 1 <= k <= len(steps):
        raise ValueError(f"finetune_steps must be in 1..{len(steps)} (the DDIM steps), got {k}")
    b = p.shape[0]
    x = torch.randn((b, expert.cfg.chunk, expert.cfg.action_dim), generator=generator, device=p.device)
    xs, nexts, logps = [], [], []
    with torch.no_grad():
        kv = expert.model.perceptual_kv(p)
        for tau in steps[:-k]:
            x = _mean(expert, x, tau, kv, c)
        for tau in steps[-k:]:
            mean = _mean(expert, x, tau, kv, c)
            noise = torch.randn(mean.shape, generator=generator, device=mean.device)
            x_next = mean + cfg.min_std * noise
            xs.append(x)
            nexts.append(x_next)
            logps.append(_gauss_log_prob(x_next, mean, cfg.min_std, cfg.act_steps))
            x = x_next
    chain = TensorDict(
        {"x": torch.stack(xs, 1), "x_next": torch.stack(nexts, 1), "log_prob": torch.stack(logps, 1)},
        batch_size=[b],
    )
    return x.clamp(-1.0, 1.0), chain


def chain_log_prob(expert, p: Tensor, c: Tensor, chain: TensorDictBase, cfg: DPPOConfig) -> Tensor:
    """log-probabilities [B, K] of a stored chain under the expert's current weights."""
    steps = _timesteps(expert)[-cfg.finetune_steps :]
    out, kv = [], expert.model.perceptual_kv(p)
    for i, tau in enumerate(steps):
        mean = _mean(expert, chain["x"][:, i], tau, kv, c)
        out.append(_gauss_log_prob(chain["x_next"][:, i], mean, cfg.min_std, cfg.act_steps))
    return torch.stack(out, 1)


class DPPOActor(TensorDictModuleBase):
    """A policy that explores as DPPO does: its last ``cfg.finetune_steps`` denoising steps
    sampled as a Gaussian policy and the chain written to ``"dppo"``, unless TorchRL's
    exploration type asks for the deterministic action (``DETERMINISTIC``, ``MODE``,
    ``MEAN``, ``MEDIAN``). Same in_keys, state and transforms as the policy it wraps."""

    _owns_tensordict_primers = True
    DETERMINISTIC = (
        ExplorationType.DETERMINISTIC,
        ExplorationType.MODE,
        ExplorationType.MEAN,
        ExplorationType.MEDIAN,
    )

    def __init__(self, policy, cfg: DPPOConfig):
        super().__init__()
        self.policy, self.cfg = policy, cfg
        self.in_keys = list(policy.in_keys)
        self.out_keys = [*policy.out_keys, DPPO_CHAIN_KEY]

    @property
    def config(self):
        return self.policy.config

    def make_tensordict_primer(self) -> TensorDictPrimer:
        return self.policy.make_tensordict_primer()

    def env_transforms(self) -> list:
        return self.policy.env_transforms()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() in self.DETERMINISTIC:
            return self.policy(tensordict)

        def explore(p: Tensor, c: Tensor, generator: torch.Generator | None) -> tuple[Tensor, dict]:
            chunk, chain = sample_chain(self.policy.expert, p, c, self.cfg, generator)
            return chunk, {DPPO_CHAIN_KEY: chain}

        return self.policy.act(tensordict, explore)


class ValueHead(nn.Module):
    """The critic: V from the policy's temporal tokens [mean(p_bar); c~]."""

    def __init__(self, perceptual_width: int, cognitive_width: int, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(perceptual_width + cognitive_width),
            nn.Linear(perceptual_width + cognitive_width, hidden),
            nn.SiLU(),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            nn.Linear(hidden, 1),
        )

    def forward(self, p: Tensor, c: Tensor) -> Tensor:
        return self.net(torch.cat([p.mean(-2), c], -1))


class DPPOLoss(LossModule):
    """Clipped PPO on the fine-tuned denoising steps + the critic's regression.

    ``forward(batch [N])`` reads the observation, ``is_init`` and the recurrent state the
    action was taken with (``memory``, ``imagination``), the chain (``"dppo"``),
    ``advantage`` [N, 1] and ``value_target`` [N, 1]. Each of the K denoising steps is a
    PPO decision sharing its env step's advantage (as in DPPO). ``approx_kl`` estimates the
    KL of the joint chain density whichever ``log_ratio`` the clip uses. Returns a TensorDict of
    ``loss_objective``, ``loss_critic`` and diagnostics (``clip_fraction``, ``approx_kl``).
    """

    def __init__(self, policy, critic: ValueHead, cfg: DPPOConfig):
        super().__init__()
        self.policy, self.critic, self.cfg = policy, critic, cfg

    def tokens(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """p_bar, c~ of a flat batch from its stored recurrent state (no episode replay; c~ as
        the DiT reads it, ``policy.expert_condition``), or
        the tokens stored under ``"dppo_tokens"`` (``p``, ``c``): with the encoder and the
        memory frozen they cannot change within an iteration, so a recipe computes them once
        instead of once per minibatch and epoch."""
        cached = td.get(DPPO_TOKENS_KEY, None)
        if cached is not None:
            return cached["p"], cached["c"]
        p, c = self.policy.temporal_tokens(td)
        return p, self.policy.expert_condition(p, c)

    def value(self, td: TensorDictBase) -> Tensor:
        p, c = self.tokens(td)
        return self.critic(p.detach(), c.detach())

    def forward(self, batch: TensorDictBase) -> TensorDict:
        p, c = self.tokens(batch)
        chain = batch.get(DPPO_CHAIN_KEY)
        new = chain_log_prob(self.policy.expert, p, c, chain, self.cfg)
        joint = new - chain["log_prob"]
        x = chain["x"]
        entries = min(self.cfg.act_steps, x.shape[-2]) * x.shape[-1]
        log_ratio = joint / entries if self.cfg.log_ratio == "mean" else joint
        ratio = log_ratio.exp()
        adv = batch.get("advantage").reshape(-1, 1)
        eps = self.cfg.clip_epsilon
        objective = -torch.min(ratio * adv, ratio.clamp(1 - eps, 1 + eps) * adv).mean()
        value = self.critic(p.detach(), c.detach())
        critic = (value - batch.get("value_target").reshape_as(value)).pow(2).mean()
        with torch.no_grad():
            clip_fraction = ((ratio - 1).abs() > eps).float().mean()
            approx_kl = (joint.exp() - 1 - joint).mean()  # of the chain's joint density, either way
        return TensorDict(
            {
                "loss_objective": objective,
                "loss_critic": self.cfg.critic_coef * critic,
                "clip_fraction": clip_fraction,
                "approx_kl": approx_kl,
            },
            batch_size=[],
        )
