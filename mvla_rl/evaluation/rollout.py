"""Roll a policy out on held-out episodes through TorchRL collectors.

Scene ``i`` of ``num_envs`` plays the held-out seeds ``seeds[i::num_envs]`` in order
(auto-reset by the collector) and the first ``episodes / num_envs`` episodes of every
scene are counted, so the set of episodes is fixed by the seeds, not by which episodes
happen to end first. ``workers = 0`` steps all scenes in this process with a
``Collector``; ``workers >= 2`` splits them over processes with a ``MultiSyncCollector``,
or with ``backend="ray"`` over Ray actors with TorchRL's ``RayCollector`` (local or, with
``ray_address``, on a running Ray cluster of several machines).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import Compose, SerialEnv, TransformedEnv
from torchrl.weight_update import SharedMemWeightSyncScheme

from mvla_rl.evaluation.stats import wilson_interval
from mvla_rl.evaluation.video import replay_frames
from mvla_rl.keys import ATTENTION_KEY
from mvla_rl.policy import MemoryVLAPolicy
from mvla_rl.schema import check_types
from mvla_rl.seeds import HELD_OUT_SEED, held_out_seeds


@dataclass
class EvalConfig:
    episodes: int = 100
    num_envs: int = 10
    workers: int = 0
    backend: str = "processes"  # processes (MultiSyncCollector) | ray (RayCollector), for workers >= 2
    ray_address: str | None = None  # a Ray cluster to join ("auto", "ray://host:10001"); None: a local one
    seed: int = HELD_OUT_SEED
    video_episodes: int = 1  # episodes of scene 0 whose frames are kept for videos
    # px of those episodes replayed for viewing (EpisodeResult.video); 0: none (suite tasks only)
    video_size: int = 224
    frames_per_batch: int = 0  # 0: num_envs * 16

    def __post_init__(self) -> None:
        check_types(self)
        for name, low in {"episodes": 1, "num_envs": 1, "workers": 0, "video_episodes": 0}.items():
            if getattr(self, name) < low:
                raise ValueError(f"{name}={getattr(self, name)} must be >= {low}")
        if self.episodes % self.num_envs:
            raise ValueError(f"episodes={self.episodes} must be a multiple of num_envs={self.num_envs}")
        if self.video_size:
            from envs.scene import check_image_size

            check_image_size(self.video_size)
        if self.backend not in ("processes", "ray"):
            raise ValueError(f"unknown backend {self.backend!r}: use 'processes' or 'ray'")


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    score: float
    length: int
    frames: np.ndarray | None = None  # uint8 [T, H, W, 3] for the video episodes: what the policy saw
    actions: np.ndarray | None = None  # float32 [T, ..., 7] for the video episodes: what it did
    video: np.ndarray | None = None  # uint8 [T, S, S, 3]: the episode replayed at EvalConfig.video_size
    extra: dict = field(default_factory=dict)


def policy_transforms(policy_config) -> list:
    """The env transforms a policy of ``policy_config`` needs (picklable, for worker processes)."""
    return MemoryVLAPolicy(policy_config).env_transforms()


def make_eval_env(task: str, num_scenes: int, seeds: list[int], image_size: int, transforms=None):
    """One process's env: ``num_scenes`` scenes of ``task`` playing ``seeds``, with
    ``transforms()`` appended (a picklable factory, or None)."""
    import envs

    if envs.is_dmc(task):  # one dm-control env per scene, stepped together by a SerialEnv
        from envs.dmc import make_dmc

        factories = [
            functools.partial(make_dmc, task, image_size, episode_seeds=seeds[i::num_scenes])
            for i in range(num_scenes)
        ]
        env = SerialEnv(num_scenes, factories) if num_scenes > 1 else factories[0]()
    else:
        env = envs.MvlaEnv(task, num_scenes=num_scenes, image_size=image_size, episode_seeds=seeds)
    return TransformedEnv(env, Compose(*transforms())) if transforms is not None else env


def make_collector(
    policy,
    task: str,
    num_envs: int,
    workers: int,
    seeds: list[int],
    image_size: int,
    frames_per_batch: int,
    total_frames: int,
    threads: int | None = None,
    backend: str = "processes",
    ray_address: str | None = None,
    cat_results: int | str = 0,
):
    """A ``Collector`` over ``num_envs`` scenes in this process (``workers`` < 2), or over
    ``workers`` workers of ``num_envs / workers`` scenes each: a ``MultiSyncCollector`` of
    processes (``threads`` torch threads per worker) or, ``backend="ray"``, a synchronous
    ``RayCollector`` of Ray actors (one CPU each). Either way a batch holds the scenes in
    order, worker ``w``'s after worker ``w - 1``'s. Scene ``i`` plays ``seeds[i::num_envs]``;
    a ``MemoryVLAPolicy``'s env transforms (or its wrapper's) are added to every env. ``cat_results="stack"``:
    the processes' batches stacked [workers, num_envs / workers, T] instead of concatenated,
    for outputs TorchRL cannot preallocate (an exploring policy's chain)."""
    if backend not in ("processes", "ray"):
        raise ValueError(f"unknown collector backend {backend!r}: use 'processes' or 'ray'")
    transforms = None
    if hasattr(policy, "env_transforms"):  # a MemoryVLAPolicy, or a wrapper of one (DPPOActor)
        transforms = functools.partial(policy_transforms, policy.config)
    if workers < 2:
        env = make_eval_env(task, num_envs, seeds, image_size, transforms)
        return Collector(
            env,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            auto_register_policy_transforms=False,  # the env already carries the policy's transforms
        )
    if num_envs % workers:
        raise ValueError(f"num_envs={num_envs} must be a multiple of workers={workers}")
    each = num_envs // workers
    # worker w holds scenes w*each .. (w+1)*each-1; interleave their seed queues for its env
    scene_seeds = [seeds[i::num_envs] for i in range(num_envs)]
    factories = [
        functools.partial(
            make_eval_env,
            task,
            each,
            [s for group in zip(*scene_seeds[w * each : (w + 1) * each], strict=True) for s in group],
            image_size,
            transforms,
        )
        for w in range(workers)
    ]
    if backend == "ray":
        return _ray_collector(factories, policy, frames_per_batch, total_frames, ray_address)
    return MultiSyncCollector(
        factories,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        cat_results=cat_results,
        num_sub_threads=threads or 1,
        auto_register_policy_transforms=False,
        # each worker acts on its own copy of the weights, replaced whole by
        # update_policy_weights_(): never a call on a mix of two versions mid-update
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
    )


def _ray_collector(factories, policy, frames_per_batch: int, total_frames: int, address: str | None):
    try:
        import ray
        from torchrl.collectors.distributed import RayCollector
    except ImportError as e:
        raise ImportError("backend='ray' needs Ray: pip install -e .[ray]") from e
    init = {"address": address} if address else {"num_cpus": len(factories), "include_dashboard": False}
    if not ray.is_initialized():
        ray.init(**init, log_to_driver=False)
    return RayCollector(
        factories,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        sync=True,  # one batch from every worker per iteration, stacked in worker order
        remote_configs={"num_cpus": 1},
        collector_kwargs={"auto_register_policy_transforms": False},
    )


def frame_budget(num_envs: int, per_scene: int, max_steps: int, frames_per_batch: int) -> int:
    """Total frames for a collector to play ``per_scene`` episodes of at most ``max_steps`` on
    each of ``num_envs`` scenes, rounded up to whole batches."""
    return -(-num_envs * (per_scene * max_steps + 1) // frames_per_batch) * frames_per_batch


def episode_traces(
    policy, task: str, seeds: list[int], num_envs: int, image_size: int, keys: list
) -> list[dict]:
    """Per-step tensor ``keys`` of the batch (e.g. ``"privileged"``, ``"action"``, ``("next",
    "score")``) for one episode per seed, in ``seeds``' order, each ``{key: array [T, ...]}``;
    scene ``i`` of ``num_envs`` plays ``seeds[i::num_envs]``. For diagnostics that need what
    happened at each step, not only the outcome."""
    import envs

    if len(seeds) % num_envs:
        raise ValueError(f"{len(seeds)} seeds must be a multiple of num_envs={num_envs}")
    per_scene = len(seeds) // num_envs
    frames_per_batch = num_envs * 16
    total = frame_budget(num_envs, per_scene, envs.max_steps(task), frames_per_batch)
    policy.eval()
    collector = make_collector(policy, task, num_envs, 0, seeds, image_size, frames_per_batch, total)
    done_eps: list[list[dict]] = [[] for _ in range(num_envs)]
    open_eps: list[list[dict]] = [[] for _ in range(num_envs)]
    with torch.no_grad():
        for batch in collector:
            batch = batch.reshape(num_envs, -1)
            done = batch["next", "done"].reshape(num_envs, -1).numpy()
            values = {k: batch[k].numpy() for k in keys}
            for i in range(num_envs):
                start = 0
                for end in np.flatnonzero(done[i]) + 1:  # an episode ends at each done step
                    parts = [*open_eps[i], {k: v[i, start:end] for k, v in values.items()}]
                    if len(done_eps[i]) < per_scene:
                        done_eps[i].append({k: np.concatenate([p[k] for p in parts]) for k in values})
                    open_eps[i], start = [], end
                if start < done.shape[1]:  # the rest goes on in the next batch
                    open_eps[i].append({k: v[i, start:] for k, v in values.items()})
            if all(len(d) >= per_scene for d in done_eps):
                break
    collector.shutdown()
    return [done_eps[i][k] for k in range(per_scene) for i in range(num_envs)]


def evaluate_policy(
    policy, task: str, cfg: EvalConfig, exclude_seeds: set[int] | None = None, image_size: int | None = None
) -> dict:
    """Success rate (with a 95% CI), mean final score and per-episode results of ``policy``.

    ``policy``: a ``MemoryVLAPolicy`` (its env transforms are added) or any TensorDict
    policy that needs none (a scripted expert, with ``image_size``).
    """
    import envs

    if cfg.episodes % cfg.num_envs:
        raise ValueError(f"episodes={cfg.episodes} must be a multiple of num_envs={cfg.num_envs}")
    per_scene = cfg.episodes // cfg.num_envs
    seeds = held_out_seeds(task, cfg.episodes, cfg.seed, exclude_seeds)
    max_steps = envs.max_steps(task)
    size = policy.config.vision.image_size if isinstance(policy, MemoryVLAPolicy) else image_size or 64
    frames_per_batch = cfg.frames_per_batch or cfg.num_envs * 16
    total = frame_budget(cfg.num_envs, per_scene, max_steps, frames_per_batch)
    policy.eval()
    start = time.perf_counter()
    collector = make_collector(
        policy,
        task,
        cfg.num_envs,
        cfg.workers,
        seeds,
        size,
        frames_per_batch,
        total,
        backend=cfg.backend,
        ray_address=cfg.ray_address,
    )
    results: list[list[EpisodeResult]] = [[] for _ in range(cfg.num_envs)]
    lengths = np.zeros(cfg.num_envs, int)
    video: list[np.ndarray] = []
    acted: list[np.ndarray] = []
    attention: list[dict] = []
    with torch.no_grad():
        for batch in collector:
            batch = batch.reshape(cfg.num_envs, -1)
            done = batch["next", "done"].reshape(cfg.num_envs, -1).numpy()
            success = batch["next", "success"].reshape(cfg.num_envs, -1).numpy()
            score = batch["next", "score"].reshape(cfg.num_envs, -1).numpy()
            for t in range(done.shape[1]):
                if len(results[0]) < cfg.video_episodes:
                    video.append(batch["observation", "image"][0, t, -3:].permute(1, 2, 0).numpy())
                    acted.append(batch["action"][0, t].numpy())
                    if ATTENTION_KEY in batch.keys(True):
                        attention.append(batch[0, t][ATTENTION_KEY].to_dict())
                lengths += 1
                for i in np.flatnonzero(done[:, t]):
                    if len(results[i]) < per_scene:
                        k = len(results[i])
                        frames = actions = None
                        if i == 0 and k < cfg.video_episodes:
                            frames, actions, video, acted = np.stack(video), np.stack(acted), [], []
                        results[i].append(
                            EpisodeResult(
                                seeds[i + k * cfg.num_envs],
                                bool(success[i, t]),
                                float(score[i, t]),
                                int(lengths[i]),
                                frames,
                                actions,
                                extra={"attention": attention} if i == 0 and k < cfg.video_episodes else {},
                            )
                        )
                        if i == 0:
                            attention = []
                    lengths[i] = 0
            if all(len(r) >= per_scene for r in results):
                break
    collector.shutdown()
    flat = [r for scene in results for r in scene]
    if cfg.video_size and not envs.is_dmc(task):
        for r in flat:
            if r.actions is not None:
                r.video = replay_frames(task, r.seed, r.actions, cfg.video_size)
    wins = sum(r.success for r in flat)
    lo, hi = wilson_interval(wins, len(flat))
    return {
        "success": wins / len(flat),
        "ci95": [lo, hi],
        "episodes": len(flat),
        # episodes that ran to the task's step limit unsuccessful: no outcome at all (e.g. a
        # touch that never lands), where the others ended in a wrong one
        "timeouts": sum(not r.success and r.length >= max_steps for r in flat) / len(flat),
        "score": float(np.mean([r.score for r in flat])),
        "seconds": time.perf_counter() - start,
        "results": flat,
    }
