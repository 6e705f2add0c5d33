"""Does a policy fit its demonstrations? Its probes, for when held-out success is low.

    python tools/diagnose_fit.py dataset=runs/benchmark/cpu/demos_main_32px policy=reactive
    python tools/diagnose_fit.py ... checkpoint=runs/benchmark/cpu/main/reactive/best
    python tools/diagnose_fit.py ... steps=0 policy=memoryvla memory.steps=1200   # the memory probe

``fit``: a fresh policy of the preset trained on ``frames`` fixed dataset frames; every
``eval_every`` steps, the mean absolute error of its first predicted action (position
dims, in action units) against the expert's, beside predicting the mean action.
``memory``: a fresh policy of the preset trained (group sampler) on up to
``memory.episodes`` episodes of ``task`` only; every ``eval_every`` steps, on the task's
last ``memory.held_out`` episodes (not trained on), the error of its first predicted
action at each episode's decision frame (the first move after the opening hold, where a
memory task's cue alone decides the action), each episode replayed in time order with its
memory carried as in a rollout. A memoryless policy cannot beat guessing there (the
median-action error); one whose memory carries the cue can. ``memory.keyframe_weight``
as in training.
``checkpoint``: that policy played on the first ``episodes`` *training* layouts of
``task``, one episode each (a policy that fails there has not fitted the data; one
that succeeds there but not on held-out seeds has over-fitted), counted as success,
failed (ended otherwise: a wrong object touched) or unfinished after ``max_steps``
(drifting or stuck); and, with ``counterfactual`` > 0, that many held-out layouts each
played once per hidden target (the ball under each cup, each colour cued), in closed
loop: a policy that ignores the cue touches the same object whatever it was, so it
succeeds for at most one target of a layout; one that recalls it, for all. Its decision
error on the task's last ``memory.held_out`` demo episodes is reported too; with
``cue.probe``, linear read-outs of the cue from the tokens the memory stores (see
``cue_probe``); with ``cue.decision``, of the cue and the target from the tokens the
action expert reads at the decision (see ``decision_probe``). Writes ``out`` (JSON).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import mvla_rl  # noqa: F401  (first: it sets MUJOCO_GL before torchrl imports mujoco)

# isort: split
import hydra
import mujoco
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import NonTensorStack, TensorDict
from torch import Tensor

import envs
from envs.base import TaskEnv
from mvla_rl import MemoryVLAPolicy
from mvla_rl.data import DemoDataset
from mvla_rl.data.atomic import write_json
from mvla_rl.data.sampling import GroupSampler, decision_frames, episode_bounds
from mvla_rl.evaluation.probes import cue_on_view, decision_tokens, layout_labels, linear_probe
from mvla_rl.evaluation.rollout import make_eval_env
from mvla_rl.keys import CHUNK_KEY
from mvla_rl.seeds import held_out_seeds
from mvla_rl.training.imitation import BatchBuilder, FrameTable, policy_for, policy_inputs


def demo_seeds(dataset: str) -> list[int]:
    """The layout seed of each episode of a demo dataset, by episode index."""
    return [e["seed"] for e in json.loads((Path(dataset) / "card.json").read_text())["episodes"]]


def first_actions(policy: MemoryVLAPolicy, batch) -> torch.Tensor:
    """The first predicted action [B, A] of single-frame rows [B, 1], each from a fresh state."""
    policy.eval()
    with torch.no_grad():
        rows = policy_inputs(batch[:, 0])
        return policy(rows.update(policy.initial_state(rows.batch_size)))[CHUNK_KEY][:, 0]


def first_action_error(policy: MemoryVLAPolicy, batch) -> list[float]:
    """MAE of the first predicted action's position dims on single-frame rows [B, 1]."""
    pred, true = first_actions(policy, batch)[:, :3], batch[CHUNK_KEY][:, 0, 0, :3]
    return (pred - true).abs().mean(0).tolist()


def train_and_measure(
    policy: MemoryVLAPolicy,
    batch: Callable[[], TensorDict],
    measure: Callable[[], list[float]],
    steps: int,
    cfg: DictConfig,
    probe: str,
    what: str,
) -> list[dict]:
    """AdamW at ``cfg.lr`` (grad clip 1.0) on ``batch()`` for ``steps``; every
    ``cfg.eval_every`` steps the position-dim MAE ``measure()`` gives, printed and kept."""
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr)
    curve, t0 = [], time.perf_counter()
    for step in range(1, steps + 1):
        policy.train()
        loss, _ = policy.loss(batch())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        if step % cfg.eval_every == 0:
            err = measure()
            curve.append({"step": step, "loss": loss.item(), "mae": err})
            print(
                f"{probe} step {step:5d}  loss {loss.item():.4f}  {what} MAE (x, y, z) "
                f"{[round(e, 3) for e in err]}  ({time.perf_counter() - t0:.0f} s)"
            )
    return curve


def fit_probe(cfg: DictConfig, table: FrameTable) -> dict:
    torch.manual_seed(cfg.seed)
    policy = policy_for(table, cfg.policy, OmegaConf.to_container(cfg.overrides, resolve=True))
    policy.seed = cfg.seed  # DDIM from a fixed noise sample when measuring
    build = BatchBuilder(table, policy.config, None)
    frames = torch.linspace(0, len(table) - 1, cfg.frames).long()
    rows = build(frames[:, None], torch.ones(len(frames), 1, dtype=torch.bool))
    true = rows[CHUNK_KEY][:, 0, 0, :3]
    baseline = (true - true.mean(0)).abs().mean(0).tolist()

    def batch() -> TensorDict:
        pick = frames[torch.randint(0, len(frames), (cfg.batch,))]
        return build(pick[:, None], torch.ones(cfg.batch, 1, dtype=torch.bool))

    curve = train_and_measure(
        policy, batch, lambda: first_action_error(policy, rows), cfg.steps, cfg, "fit", "first-action"
    )
    print(f"mean-action MAE (x, y, z) {[round(b, 3) for b in baseline]}")
    return {
        "policy": cfg.policy,
        "frames": cfg.frames,
        "batch": cfg.batch,
        "lr": cfg.lr,
        "mean_action_mae": baseline,
        "curve": curve,
    }


def decision_error(policy: MemoryVLAPolicy, build: BatchBuilder, decision: Tensor) -> list[float]:
    """MAE of the first predicted action's position dims at the decision frames, each
    episode replayed from its start in step mode with its memory carried."""
    starts = episode_bounds(build.table.episode)[0][decision]
    span = int((decision - starts).max()) + 1
    idx = starts[:, None] + torch.arange(span)
    idx = torch.minimum(idx, decision[:, None])  # rows past their decision repeat it (unread)
    is_init = torch.zeros_like(idx, dtype=torch.bool)
    is_init[:, 0] = True
    rows = build(idx, is_init)
    state = policy.initial_state((len(decision),))
    pred = torch.empty(len(decision), 3)
    policy.eval()
    with torch.no_grad():
        for t in range(span):
            td = policy_inputs(rows[:, t])
            td.update(state)
            out = policy(td)
            state = out["next"].select(*state.keys())
            at = starts + t == decision
            pred[at] = out[CHUNK_KEY][at, 0, :3]
    true = build.table.action[decision, :3]
    return (pred - true).abs().mean(0).tolist()


def memory_probe(cfg: DictConfig, table: FrameTable) -> dict:
    m = cfg.memory
    torch.manual_seed(cfg.seed)
    mask = decision_frames(table.action, table.episode) & (table.task == table.tasks.index(cfg.task))
    decision = torch.nonzero(mask).squeeze(-1)
    ids = table.episode[decision]
    if len(ids) <= m.held_out:
        raise ValueError(
            f"{len(ids)} episodes of {cfg.task} open with a hold: too few for memory.held_out={m.held_out}"
        )
    train_ids = ids[: len(ids) - m.held_out][: m.episodes]
    test_decision = decision[len(ids) - m.held_out :]
    policy = policy_for(table, cfg.policy, OmegaConf.to_container(cfg.overrides, resolve=True))
    policy.seed = cfg.seed
    build = BatchBuilder(table, policy.config, None, m.keyframe_weight)
    frames = torch.nonzero(torch.isin(table.episode, train_ids)).squeeze(-1)
    sampler = GroupSampler(table.episode[frames], m.rows, m.window, cfg.seed)
    true = table.action[test_decision, :3]
    baseline = (true - true.median(0).values).abs().mean(0).tolist()

    def batch() -> TensorDict:
        idx, is_init = sampler.sample()
        return build(frames[idx], is_init)

    curve = train_and_measure(
        policy,
        batch,
        lambda: decision_error(policy, build, test_decision),
        m.steps,
        cfg,
        "memory",
        "held-out decision-frame",
    )
    print(f"median-action MAE (x, y, z) {[round(b, 3) for b in baseline]}")
    return {
        "policy": cfg.policy,
        "task": cfg.task,
        "train_episodes": len(train_ids),
        "held_out_episodes": len(test_decision),
        "keyframe_weight": m.keyframe_weight,
        "lr": cfg.lr,
        "seed": cfg.seed,
        "median_action_mae": baseline,
        "curve": curve,
    }


def training_layouts(cfg: DictConfig, policy: MemoryVLAPolicy) -> dict:
    card = json.loads((Path(cfg.dataset) / "card.json").read_text())
    seeds = [e["seed"] for e in card["episodes"] if e["task"] == cfg.task][: cfg.episodes]
    env = make_eval_env(cfg.task, len(seeds), seeds, policy.config.vision.image_size, policy.env_transforms)
    traj = env.rollout(cfg.max_steps, policy, break_when_any_done=False)
    done = traj["next", "done"].reshape(len(seeds), -1)
    first = (done.long().cumsum(1) - done.long()) == 0  # the steps of each env's first episode
    ended = done.any(1)
    wins = (traj["next", "success"].reshape(len(seeds), -1) & first).any(1)
    outcome = {
        "success": int(wins.sum()),
        "failed": int((ended & ~wins).sum()),  # ended without success: e.g. a wrong cup touched
        "unfinished": int((~ended).sum()),  # still going after max_steps: drifting, or stuck
    }
    print(f"{cfg.task}: of {len(seeds)} of its training layouts, by {cfg.checkpoint}: {outcome}")
    return {
        "task": cfg.task,
        "episodes": len(seeds),
        "success": outcome["success"] / len(seeds),
        "outcomes": outcome,
        "checkpoint": cfg.checkpoint,
    }


def counterfactual(cfg: DictConfig, policy: MemoryVLAPolicy) -> dict:
    """Held-out layouts x every hidden target, played in closed loop (see the docstring)."""
    task_cls = envs.task_class(cfg.task)
    choices = getattr(task_cls, "n_choices", None)
    if choices is None:
        raise ValueError(f"counterfactual plays touch-choice memory tasks, not {cfg.task}")
    seeds = held_out_seeds(cfg.task, cfg.counterfactual)
    size = policy.config.vision.image_size
    games = []
    for seed in seeds:
        for target in range(choices):
            env = TaskEnv(task_cls, image_size=size)
            env.reset(options={"episode_seed": seed})
            env.sim.task.set_hidden(env.sim.model, env.sim.data, target)
            mujoco.mj_forward(env.sim.model, env.sim.data)
            games.append(env)
    obs = [env._obs() for env in games]
    n = len(games)
    state = policy.initial_state((n,))
    playing, success = torch.ones(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
    policy.eval()
    for t in range(cfg.max_steps):
        td = TensorDict(
            {
                "observation": {
                    "image": torch.from_numpy(np.stack([o["image"] for o in obs])).permute(0, 3, 1, 2),
                    "state": torch.from_numpy(np.stack([o["state"] for o in obs])),
                },
                "is_init": torch.full((n, 1), t == 0),
            },
            batch_size=[n],
        )
        td.set("language_instruction", NonTensorStack.from_list([o["instruction"] for o in obs]))
        td.update(state)
        with torch.no_grad():
            out = policy(td)
        state = out["next"].select(*state.keys())
        for i in torch.nonzero(playing).squeeze(-1).tolist():
            obs[i], _, terminated, truncated, info = games[i].step(out["action"][i].numpy())
            if terminated or truncated:
                playing[i], success[i] = False, bool(info["success"])
        if not playing.any():
            break
    for env in games:
        env.close()
    per_layout = success.view(len(seeds), choices).sum(-1)
    by = torch.bincount(per_layout, minlength=choices + 1).tolist()
    print(f"{cfg.task}: {len(seeds)} held-out layouts x {choices} targets, layouts by successes {by}")
    return {
        "layouts": len(seeds),
        "targets": choices,
        "success": float(success.float().mean()),
        "layouts_by_successes": by,  # index k: layouts where the policy succeeded for k targets
        "unfinished": int(playing.sum()),
    }


def cue_probe(cfg: DictConfig, table: FrameTable, policy: MemoryVLAPolicy) -> dict:
    """Is the cue in the tokens the memory stores? Linear read-outs of the cue (see
    ``mvla_rl.evaluation.probes``) from each demo episode's first frame, where the cue is
    on view: from its pixels, from the checkpoint's perceptual and cognitive tokens, and
    from those of a freshly initialised policy of the same config (what training changed).
    Fitted on the first ``cue.train_fraction`` of the episodes, scored on the rest."""
    first = torch.nonzero((table.step == 0) & (table.task == table.tasks.index(cfg.task))).squeeze(-1)
    seeds = demo_seeds(cfg.dataset)
    layouts = layout_labels(cfg.task, [seeds[i] for i in table.episode[first].tolist()], table.image_size)
    labels = layouts["cue"]
    n_train = int(cfg.cue.train_fraction * len(first))
    rows = BatchBuilder(table, policy.config, None)(
        first[:, None], torch.ones(len(first), 1, dtype=torch.bool)
    )
    td = policy_inputs(rows[:, 0])
    torch.manual_seed(cfg.seed)
    fresh = MemoryVLAPolicy(policy.config)
    features = {"pixels": table.image[first]}
    for name, net in (("checkpoint", policy), ("fresh", fresh)):
        with torch.no_grad():
            p, c = net.eval().encode(td)
        features |= {f"{name}_perceptual": p, f"{name}_cognitive": c}
    accuracy = {k: linear_probe(x, labels, n_train, cfg.cue.weight_decay) for k, x in features.items()}
    majority = float((labels[n_train:] == labels[:n_train].mode().values).float().mean())
    print(
        f"{cfg.task} cue read-out accuracy on {len(first) - n_train} held-out episodes: "
        f"{ {k: round(v, 3) for k, v in accuracy.items()} } (majority class {majority:.3f})"
    )
    return {
        "task": cfg.task,
        "classes": len(labels.unique()),
        "train_episodes": n_train,
        "held_out_episodes": len(first) - n_train,
        "majority_class": majority,
        "accuracy": accuracy,
    }


def decision_probe(cfg: DictConfig, table: FrameTable, policy: MemoryVLAPolicy) -> dict:
    """Is the answer in the tokens the action expert reads at the decision? Linear
    read-outs at each demo episode's decision frame (the first move after the opening
    hold) of the cue and of the target (the object to touch), from the encoder's tokens of
    that frame (which show the choices but not the cue) and from the memory-augmented ones.
    The cue in p~ / c~ but not the target: retrieval works and matching the cue against
    the choices does not; neither: retrieval fails. A policy without the bank: its
    encoder's tokens only (a frame stack's hold the cue where it is still in the stack).
    Episodes split as in ``cue_probe``."""
    mask = decision_frames(table.action, table.episode) & (table.task == table.tasks.index(cfg.task))
    decision = torch.nonzero(mask).squeeze(-1)
    seeds = demo_seeds(cfg.dataset)
    labels = layout_labels(cfg.task, [seeds[i] for i in table.episode[decision].tolist()], table.image_size)
    n_train = int(cfg.cue.train_fraction * len(decision))
    # every episode opens with its cue on view, so the running max is the episode's last cue frame
    cue = cue_on_view(cfg.task, DemoDataset(cfg.dataset).frames["privileged"])
    last_cue = torch.where(cue, torch.arange(len(cue)), -1).cummax(0).values[decision]
    since = (decision - last_cue).tolist()
    features, attention = decision_tokens(policy, BatchBuilder(table, policy.config, None), decision)
    accuracy = {
        what: {k: linear_probe(x, y, n_train, cfg.cue.weight_decay) for k, x in features.items()}
        for what, y in labels.items()
    }
    majority = {
        what: float((y[n_train:] == y[:n_train].mode().values).float().mean()) for what, y in labels.items()
    }
    for what in labels:
        print(
            f"{cfg.task} {what} read-out at the decision frame, {len(decision) - n_train} held-out episodes: "
            f"{ {k: round(v, 3) for k, v in accuracy[what].items()} } (majority class {majority[what]:.3f})"
        )
    print(f"frames from the last with the cue on view to the decision: {min(since)}-{max(since)}")
    report = {
        "task": cfg.task,
        "train_episodes": n_train,
        "held_out_episodes": len(decision) - n_train,
        "frames_since_cue": [min(since), max(since)],
        "majority_class": majority,
        "accuracy": accuracy,
    }
    if attention is not None:  # where the retrieval looks: the entries written with the cue on view
        starts = episode_bounds(table.episode)[0][decision]
        report["attention_on_cue"] = {}
        for s in policy.memory.streams:
            valid = attention[f"{s}_valid"]
            frame = (starts[:, None] + attention[f"{s}_time"].long()).clamp(max=len(cue) - 1)
            on_cue = cue[frame] & valid
            mass = float((attention[s] * on_cue).sum(-1).mean())
            share = float((on_cue.sum(-1) / valid.sum(-1).clamp(min=1)).mean())
            report["attention_on_cue"][s] = {"mass": mass, "share_of_entries": share}
            print(f"{s} retrieval: attention on the cue's entries {mass:.3f}, their share {share:.3f}")
    return report


def checkpoint_probes(cfg: DictConfig, table: FrameTable) -> dict:
    """The training layouts, the decision error and the counterfactual of ``cfg.checkpoint``."""
    policy = MemoryVLAPolicy.from_pretrained(cfg.checkpoint, seed=cfg.seed)
    report = {"training_layouts": training_layouts(cfg, policy)}
    mask = decision_frames(table.action, table.episode) & (table.task == table.tasks.index(cfg.task))
    decision = torch.nonzero(mask).squeeze(-1)[-cfg.memory.held_out :]
    build = BatchBuilder(table, policy.config, None)
    report["decision_error"] = decision_error(policy, build, decision)
    print(f"decision-frame MAE (x, y, z) {[round(e, 3) for e in report['decision_error']]}")
    if cfg.counterfactual > 0:
        report["counterfactual"] = counterfactual(cfg, policy)
    if cfg.cue.probe:
        report["cue"] = cue_probe(cfg, table, policy)
    if cfg.cue.decision:
        report["decision"] = decision_probe(cfg, table, policy)
    return report


@hydra.main(config_path="configs", config_name="diagnose_fit", version_base="1.3")
def main(cfg: DictConfig) -> None:
    table = FrameTable([cfg.dataset])
    report = {"dataset": cfg.dataset}  # each fresh-policy probe names its policy; a checkpoint runs its own
    if cfg.steps > 0:
        report["fit"] = fit_probe(cfg, table)
    if cfg.memory.steps > 0:
        report["memory"] = memory_probe(cfg, table)
    if cfg.checkpoint:
        report |= checkpoint_probes(cfg, table)
    write_json(Path(cfg.out), report)
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
