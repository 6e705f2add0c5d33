"""RL fine-tuning of an imitation checkpoint with DPPO-style PPO (TorchRL collector + GAE).

    python recipes/finetune_rl.py policy=runs/imitation/memoryvla/final task=ShellGameTouch

Per iteration: a ``Collector`` rolls the policy out with its last denoising steps as a
Gaussian policy (the chain is stored with the batch, beside the memory the action was
taken with); the critic (a head on the policy's temporal tokens) gives V(s) and V(s')
from the stored states; TorchRL's GAE gives advantages at the environment level; a few
epochs of clipped PPO update the action expert (and, optionally, the whole policy). The
first ``critic_warmup`` iterations fit only the critic: advantages from a random critic
would move the actor at random.
Success on the test seeds before and after, on validation seeds in between; a checkpoint each iteration
(``resume`` continues); a success curve. One MDP step is one policy call: the first
``dppo.act_steps`` actions of its chunk run in the env as one macro action (DPPO's action
chunking; rewards summed), in the rollouts and in the before/after evaluation alike.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import mvla_rl  # noqa: F401  (first: it sets MUJOCO_GL before torchrl imports mujoco)

# isort: split
import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.objectives.value.functional import generalized_advantage_estimate
from tqdm import tqdm

from mvla_rl import MemoryVLAPolicy
from mvla_rl.data.atomic import write_json
from mvla_rl.data.sampling import GroupSampler
from mvla_rl.evaluation.rollout import EvalConfig, evaluate_policy, make_collector
from mvla_rl.rl import DPPO_TOKENS_KEY, REWARDS, DPPOActor, DPPOConfig, DPPOLoss, ValueHead, rl_reward
from mvla_rl.seeds import HELD_OUT_SEED, VALIDATION_SEED
from mvla_rl.training.checkpoint import load_checkpoint, make_logger, save_checkpoint
from mvla_rl.training.imitation import BatchBuilder, FrameTable
from mvla_rl.training.optim import adamw


class DemoBatches:
    """The behaviour-cloning regulariser's data: [bc_batch, bc_window] groups of demo
    frames (the imitation trainer's group sampler, no augmentation)."""

    def __init__(self, policy, cfg: DictConfig):
        if not cfg.bc_dataset:
            raise ValueError("dppo.bc_coef > 0 needs bc_dataset=<a demo dataset of the task>")
        table = FrameTable([cfg.bc_dataset])
        self.build = BatchBuilder(table, policy.config, None)
        self.sampler = GroupSampler(table.episode, cfg.bc_batch, cfg.bc_window, cfg.seed)
        self.demo_seeds = table.demo_seeds

    def __call__(self):
        return self.build(*self.sampler.sample())


def success(policy, cfg, exclude: set[int], seed: int = HELD_OUT_SEED) -> float:
    """Deterministic success on ``cfg.eval_episodes`` episodes of ``seed``'s layouts: the
    test seeds for before / after, the validation seeds for the curve in between (what a
    user watches to stop or tune a run must not be the test)."""
    ecfg = EvalConfig(episodes=cfg.eval_episodes, num_envs=cfg.eval_envs, video_episodes=0, seed=seed)
    return evaluate_policy(policy, cfg.task, ecfg, exclude)["success"]


@hydra.main(config_path="configs", config_name="finetune_rl", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.reward not in REWARDS:
        raise ValueError(f"unknown reward {cfg.reward!r}: use one of {REWARDS}")
    dppo = DPPOConfig(**OmegaConf.to_container(cfg.dppo, resolve=True))
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out_dir)
    # one MDP step = one policy call: the chunk's first act_steps actions run in the env
    # as one macro action (TorchRL MultiAction), rewards summed over them
    execution = {"mode": "chunk", "open_loop_steps": dppo.act_steps}
    policy = MemoryVLAPolicy.from_pretrained(cfg.policy, config_overrides={"execution": execution}, seed=None)
    critic = ValueHead(policy.encoder.perceptual_width, policy.encoder.cognitive_width)
    loss_fn = DPPOLoss(policy, critic, dppo)
    if cfg.train_expert_only:  # no gradient into the frozen encoder and memory
        policy.requires_grad_(False)
        policy.expert.requires_grad_(True)
    actor_params = [p for p in policy.parameters() if p.requires_grad]
    opt = adamw(
        [{"params": actor_params, "lr": cfg.lr_actor}, {"params": critic.parameters(), "lr": cfg.lr_critic}]
    )
    ckpt = out / "checkpoint.pt"
    state = {"iteration": 0, "seconds": 0.0, "curve": [], "validation": []}
    demos = DemoBatches(policy, cfg) if dppo.bc_coef > 0 else None
    exclude: set[int] = demos.demo_seeds if demos is not None else set()
    if cfg.resume and ckpt.exists():
        state = load_checkpoint(ckpt, policy=policy, critic=critic, optimizer=opt)
        if demos is not None:
            demos.sampler.load_state_dict(state.pop("bc_sampler"))
    if not state["curve"]:
        state["curve"].append((0, 0.0, success(policy, cfg, exclude)))
        state["validation"].append((0, 0.0, success(policy, cfg, exclude, VALIDATION_SEED)))
        print(f"before: success {state['curve'][0][2]:.1%} on {cfg.eval_episodes} held-out episodes")
    logger = make_logger(cfg.logger, out, "finetune_rl", state["iteration"])
    size = policy.config.vision.image_size
    fpb = cfg.num_envs * cfg.steps_per_env
    t0 = time.perf_counter() - state["seconds"]
    bar = tqdm(range(state["iteration"], cfg.iterations), initial=state["iteration"], total=cfg.iterations)
    actor = DPPOActor(policy, dppo)  # explores under the collector's RANDOM exploration type
    # one collector for the whole run; episodes continue across iterations (GAE bootstraps
    # the cut). In process (workers < 2) it steps the same policy object, so every update is
    # used at once; with workers >= 2 (a MultiSyncCollector) the weights are sent after each
    # update, and as each batch's chain holds the log-probabilities of the weights that
    # acted, PPO's ratio stays exact if a worker acted with the previous update's
    collector = make_collector(
        actor.eval(), cfg.task, cfg.num_envs, cfg.workers, [], size, fpb, -1, cat_results="stack"
    )
    collector.set_seed(cfg.seed + state["iteration"])
    batches = iter(collector)
    for it in bar:
        actor.eval()
        batch = next(batches)
        if batch.ndim == 3:  # [workers, scenes per worker, T]: the scenes in worker order
            batch = batch.flatten(0, 1)
        with torch.no_grad():
            flat, nxt = batch.reshape(-1), batch["next"].reshape(-1)
            p, c = loss_fn.tokens(flat)
            value = critic(p, c).view(*batch.shape, 1)
            next_value = loss_fn.value(nxt).view(*batch.shape, 1)
            if cfg.train_expert_only:  # frozen encoder and memory: the tokens are fixed this iteration
                tokens = TensorDict({"p": p, "c": c}, batch_size=[flat.numel()])
                batch.set(DPPO_TOKENS_KEY, tokens.reshape(batch.shape))
            adv, target = generalized_advantage_estimate(
                dppo.gamma,
                dppo.lmbda,
                value,
                next_value,
                rl_reward(batch, cfg.reward),
                batch["next", "done"],
                batch["next", "terminated"],
            )
        batch.set("advantage", (adv - adv.mean()) / (adv.std() + 1e-8))
        batch.set("value_target", target)
        data = batch.reshape(-1)
        policy.train()
        stats = []
        warming = it < cfg.critic_warmup  # the critic alone: the actor's loss is not applied
        for _ in range(cfg.epochs):
            for idx in torch.randperm(data.shape[0]).split(cfg.minibatch):
                losses = loss_fn(data[idx])
                total = losses["loss_critic"] + (0.0 if warming else losses["loss_objective"])
                if demos is not None and not warming:  # keep the expert close to the demonstrations
                    bc, _ = policy.loss(demos())
                    total = total + dppo.bc_coef * bc
                    losses["loss_bc"] = bc.detach()
                opt.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(actor_params + list(critic.parameters()), 1.0)
                opt.step()
                stats.append({k: float(v.detach()) for k, v in losses.items()})
        collector.update_policy_weights_()  # the workers act with the updated expert
        mean = {k: float(np.mean([s[k] for s in stats])) for k in stats[0]}
        for k, v in mean.items():
            logger.log_scalar(k, v, step=it)
        episodes = int(batch["next", "done"].sum())
        wins = int((batch["next", "done"] & batch["next", "success"]).sum())
        logger.log_scalar("train_success", wins / max(1, episodes), step=it)
        bar.set_postfix(
            kl=f"{mean['approx_kl']:.4f}",
            clip=f"{mean['clip_fraction']:.2f}",
            train_succ=f"{wins}/{episodes}",
        )
        minutes = (time.perf_counter() - t0) / 60
        last = it + 1 == cfg.iterations or minutes >= cfg.max_minutes
        if (it + 1) % cfg.eval_every == 0 and not last:
            state["validation"].append((it + 1, minutes, success(policy, cfg, exclude, VALIDATION_SEED)))
            logger.log_scalar("val_success", state["validation"][-1][2], step=it)
        if last:
            state["curve"].append((it + 1, minutes, success(policy, cfg, exclude)))
            logger.log_scalar("test_success", state["curve"][-1][2], step=it)
        state.update(iteration=it + 1, seconds=time.perf_counter() - t0)
        extra = {"bc_sampler": demos.sampler.state_dict()} if demos is not None else {}
        save_checkpoint(ckpt, policy=policy, critic=critic, optimizer=opt, **state, **extra)
        if minutes >= cfg.max_minutes:
            break
    collector.shutdown()
    policy.eval().save_pretrained(out / "final")
    curve = np.array(state["curve"])
    _plot(curve, np.array(state["validation"]), out / "success_curve.png", cfg.task)
    report = {
        cfg.task: {
            "before": float(curve[0, 2]),
            "after": float(curve[-1, 2]),
            "episodes": cfg.eval_episodes,
            "minutes": float(curve[-1, 1]),
        }
    }
    results = Path(cfg.results)
    merged = json.loads(results.read_text()) if results.exists() else {}
    merged.update(report)
    write_json(results, merged)
    r = report[cfg.task]
    print(f"{cfg.task}: success {r['before']:.1%} -> {r['after']:.1%} in {r['minutes']:.1f} min ({results})")


def _plot(test: np.ndarray, validation: np.ndarray, path: Path, task: str) -> None:
    """Validation success through the run (a line) and the test seeds' before / after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 3))
    ax.plot(validation[:, 1], validation[:, 2] * 100, marker="o", label="validation seeds")
    ax.plot(test[:, 1], test[:, 2] * 100, marker="*", markersize=10, ls="none", label="test seeds")
    ax.set(xlabel="minutes of RL fine-tuning", ylabel="success (%)", title=task, ylim=(0, 100))
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
