"""Evaluate a trained policy on held-out seeds (never demo seeds) through TorchRL collectors.

    python recipes/evaluate.py policy=runs/imitation/memoryvla/final tasks=[ShellGameTouch]
    python recipes/evaluate.py ... episodes=100 num_envs=10 workers=2   # MultiSyncCollector, 2 processes
    python recipes/evaluate.py ... workers=2 backend=ray   # RayCollector (ray_address=auto: a cluster)
    python recipes/evaluate.py ... +overrides.execution.ensemble_chunks=1   # each step's own chunk only

Per task: success rate with a 95% Wilson interval and the mean final score, in a JSON
file; mp4 videos of the first ``video_episodes`` episodes of scene 0; for policies with
memory, the memory-attention figure of the first episode.
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

import envs
from mvla_rl import MemoryVLAPolicy
from mvla_rl.data.atomic import write_json
from mvla_rl.evaluation.attention import cue_steps, save_attention_figure
from mvla_rl.evaluation.rollout import EvalConfig, evaluate_policy
from mvla_rl.evaluation.video import write_video


def demo_seeds(policy_dir: Path) -> set[int]:
    """The demo seeds of the datasets the policy was trained on (to refuse them as test seeds)."""
    summary = policy_dir.parent / "summary.json"
    seeds: set[int] = set()
    if summary.exists():
        for path in json.loads(summary.read_text()).get("datasets", []):
            card = Path(path) / "card.json"
            if card.exists():
                seeds |= {e["seed"] for e in json.loads(card.read_text())["episodes"]}
    return seeds


def write_episode_media(
    r: dict, policy: MemoryVLAPolicy, task: str, out: Path, name: str | None = None
) -> None:
    """The videos of ``evaluate_policy``'s recorded episodes ``r`` under ``out`` and, with memory,
    the attention figure: per task and numbered (``{task}_ep{i}_{outcome}.mp4``), or under a
    policy's ``name`` beside others' (``{name}_{task}_{outcome}.mp4``, the demo's)."""
    prefix = f"{name}_" if name else ""
    for i, ep in enumerate(e for e in r["results"] if e.frames is not None):
        outcome = "success" if ep.success else "fail"
        stem = f"{prefix}{task}_{outcome}" if name else f"{task}_ep{i}_{outcome}"
        write_video(ep.video if ep.video is not None else ep.frames, out / f"{stem}.mp4")
        if ep.extra.get("attention"):
            save_attention_figure(
                ep.extra["attention"],
                out / f"{prefix}{task}_memory_attention.png",
                policy.memory.streams,
                title=f"{name + ' on ' if name else ''}{task}, layout seed {ep.seed}: {outcome}",
                cue=cue_steps(task, ep.seed),
            )


@hydra.main(config_path="configs", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    tasks = list(cfg.tasks) if not isinstance(cfg.tasks, str) else None
    if not tasks:
        raise SystemExit(f"tasks={cfg.tasks!r} must be a non-empty list: tasks=[ShellGameTouch,...]")
    for task in tasks:  # every task checked before anything is evaluated or written
        envs.max_steps(task)
    policy_dir = Path(cfg.policy)
    overrides = OmegaConf.to_container(cfg.overrides)
    ecfg = EvalConfig(
        episodes=cfg.episodes,
        num_envs=cfg.num_envs,
        workers=cfg.workers,
        backend=cfg.backend,
        ray_address=cfg.ray_address,
        video_episodes=cfg.video_episodes,
    )
    policy = MemoryVLAPolicy.from_pretrained(policy_dir, config_overrides=overrides, seed=cfg.seed)
    policy.record_memory_attention(cfg.figure and policy.memory is not None)
    out = Path(cfg.out_dir)
    report = {
        "policy": str(policy_dir),
        "overrides": overrides,
        "episodes_per_task": cfg.episodes,
        "tasks": {},
    }
    exclude = demo_seeds(policy_dir)
    for task in tasks:
        r = evaluate_policy(policy, task, ecfg, exclude)
        report["tasks"][task] = {k: r[k] for k in ("success", "ci95", "episodes", "score", "seconds")}
        write_episode_media(r, policy, task, out)
        lo, hi = r["ci95"]
        print(
            f"{task:20s} success {r['success']:6.1%} [{lo:.1%}, {hi:.1%}]  score {r['score']:5.1f}  "
            f"({r['episodes']} episodes, {r['seconds']:.0f} s)"
        )
    write_json(out / "eval.json", report)
    print(f"wrote {out / 'eval.json'}")


if __name__ == "__main__":
    main()
