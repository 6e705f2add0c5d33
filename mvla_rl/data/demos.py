"""Expert demonstrations: collection (multi-process, resumable) and the dataset on disk.

Layout of a dataset directory::

    config.json            what was asked for (checked on resume)
    episodes/<task>/<i>/   one finished episode, a memory-mapped TensorDict (atomic)
    frames/                all episodes, one memory-mapped TensorDict [N] (atomic)
    card.json              tasks, seeds, counts, expert success rate, frame keys

Each frame holds the VLA-schema fields (``("observation", "image")`` uint8 [3, H, W],
``("observation", "state")``, ``language_instruction``, ``action``), the privileged
state (zero-padded to the widest task's size; ``card["privileged_size"]`` gives
each task's own), and ``reward``, ``done``, ``terminated``, ``truncated``, ``success``, ``score``
(after the action), ``episode``, ``step``, ``task_id`` and ``is_init``.
Episode ``i`` of a task always has the seed ``episode_seed(seed, task, i)``, so a
dataset does not depend on the number of workers or on interruptions.

Every memory-mapped directory (each shard and ``frames/``) holds a manifest of its files'
sizes and checksums, written with them: ``DemoDataset`` checks it on open (sizes always,
checksums unless ``checksum=False``) and names a damaged file instead of reading it, and a
resumed collection re-collects a damaged shard instead of merging it.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import shutil
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from tqdm import tqdm

from mvla_rl.data.atomic import (
    MANIFEST,
    DamagedDataError,
    file_digest,
    remove_partial,
    verify_directory,
    write_json,
    write_memmap,
)
from mvla_rl.keys import NEXT_KEYS
from mvla_rl.schema import check_types
from mvla_rl.seeds import episode_seed

FORMAT = "mvla-demos/1"


@dataclass
class DemoConfig:
    """What to collect. ``tasks`` is one name or a list; ``episodes`` is per task."""

    tasks: list[str] = field(default_factory=lambda: ["ShellGameTouch"])
    episodes: int = 10
    seed: int = 0
    workers: int = 1
    image_size: int = 64
    wrist_camera: bool = False
    out_dir: str = "data/demos"
    memoryless: bool = False
    oracle_dir: str | None = None  # dm-control tasks: <oracle_dir>/<task>.zip (recipes/dmc_oracle_demos.py)
    # DART-style noise injection (Laskey et al., 2017): where the expert moves, the executed
    # translation (the first 3 action dimensions) gets Gaussian noise of this standard
    # deviation (action units, the expert's range is [-1, 1]) while the recorded action is the
    # expert's own, so the demos show how to come back from the drift a policy's errors cause.
    # 0: the expert's actions
    action_noise: float = 0.0
    noise_correlation: float = 0.0  # step-to-step correlation of the noise (AR(1), in [0, 1))

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            self.tasks = [self.tasks]
        self.tasks = list(self.tasks)
        check_types(self)
        if not self.tasks:
            raise ValueError("tasks is empty: name at least one task, e.g. tasks=[ShellGameTouch]")
        for name, low in {"episodes": 1, "workers": 1}.items():
            if getattr(self, name) < low:
                raise ValueError(f"{name}={getattr(self, name)} must be >= {low}")
        if self.action_noise < 0 or not 0 <= self.noise_correlation < 1:
            raise ValueError(
                f"action_noise={self.action_noise} must be >= 0 and noise_correlation="
                f"{self.noise_correlation} in [0, 1)"
            )
        import envs
        from envs.scene import check_image_size

        for task in self.tasks:
            envs.max_steps(task)  # an unknown task is a KeyError naming the known ones
            if self.action_noise and envs.is_dmc(task):
                raise ValueError(
                    f"action_noise perturbs the suite's tool translation; {task} is a dm-control task: "
                    "collect it with action_noise=0"
                )
        check_image_size(self.image_size)

    def identity(self) -> dict:
        """The fields that determine the dataset's content."""
        d = asdict(self)
        d.pop("workers")
        d.pop("out_dir")
        if d["action_noise"] == 0:  # the expert's own actions: the identity datasets had before the option
            d.pop("action_noise")
            d.pop("noise_correlation")
        if d["oracle_dir"] is None:  # the suite's scripted experts made the actions
            from envs.experts import EXPERT_VERSION

            d.pop("oracle_dir")
            d["expert_version"] = EXPERT_VERSION
        versions = task_versions(self.tasks)
        if versions:  # tasks past their first version (v0 is the unmarked default)
            d["task_versions"] = versions
        return d


def task_versions(tasks: list[str]) -> dict[str, int]:
    """The suite tasks among ``tasks`` whose version is above 0, with their version."""
    import envs

    return {t: envs.task_class(t).version for t in tasks if not envs.is_dmc(t) and envs.task_class(t).version}


def task_label(task: str, version: int) -> str:
    """``task``, or ``task-vN`` when results of it came from version N, not the current one."""
    import envs

    if envs.is_dmc(task) or task not in envs.TASKS or envs.task_class(task).version == version:
        return task
    return f"{task}-v{version}"


def check_task_versions(path: Path, card: dict) -> None:
    """Refuse a dataset whose episodes come from another version of a suite task (its
    frames would be mixed, silently, with the current task's)."""
    import envs

    if "source" in card:  # imported (LeRobot): its tasks are the source's, not the suite's
        return
    recorded = card.get("task_versions", {})
    for task in card.get("tasks", []):
        if envs.is_dmc(task) or task not in envs.TASKS:
            continue
        now, then = envs.task_class(task).version, int(recorded.get(task, 0))
        if now != then:
            raise ValueError(
                f"{path} holds {task}-v{then} episodes, but the suite's {task} is now v{now} "
                f"(what an episode shows or scores changed): collect its demos again, into a new out_dir"
            )


def record_episode(
    env, expert, seed: int, max_steps: int, action_noise: float = 0.0, noise_correlation: float = 0.0
) -> TensorDict:
    """Roll the expert out for one episode of ``env`` (batch []) with a given seed. With
    ``action_noise`` the executed translation is perturbed (``translation_noise``, drawn
    from ``seed``) and the recorded ``"action"`` is the expert's."""
    from envs import SEED_KEY

    start = env.reset(TensorDict({SEED_KEY: torch.tensor(seed)}, []))
    policy = expert
    if action_noise > 0:
        noise = translation_noise(seed, max_steps, action_noise, noise_correlation)
        policy = _Perturbed(expert, noise)
    traj = env.rollout(max_steps, policy, auto_reset=False, tensordict=start, break_when_any_done=True)
    if action_noise > 0:
        traj.set("action", traj.pop(EXPERT_ACTION))
    nxt = traj.get("next")
    frames = traj.exclude("next", SEED_KEY, *NEXT_KEYS)
    for key in NEXT_KEYS:
        frames.set(key, nxt.get(key))
    steps = torch.arange(traj.shape[0])
    frames.set("step", steps)
    frames.set("is_init", (steps == 0).unsqueeze(-1))
    return frames


EXPERT_ACTION = "expert_action"  # the expert's action where a perturbed one was executed


def translation_noise(seed: int, steps: int, std: float, correlation: float) -> Tensor:
    """[steps, 3] AR(1) noise, n_t = r n_{t-1} + sqrt(1 - r^2) std e_t (stationary standard
    deviation ``std``), the same for the same ``seed``."""
    gen = torch.Generator().manual_seed(seed)
    e = torch.randn(steps, 3, generator=gen) * std
    scale = (1 - correlation**2) ** 0.5
    noise = torch.empty_like(e)
    noise[0] = e[0]
    for t in range(1, steps):  # a short loop, once per demo episode
        noise[t] = correlation * noise[t - 1] + scale * e[t]
    return noise


class _Perturbed:
    """The expert, its action kept as ``EXPERT_ACTION`` and the executed ``"action"``'s
    translation perturbed by the next row of ``noise`` (one episode's) where the expert
    moves: where it holds still (waiting for a cue) it does not correct a drift, so
    noise there would only move the scene's start away from where a policy starts."""

    def __init__(self, expert, noise: Tensor):
        self.expert, self.noise, self.step = expert, noise, 0

    def __call__(self, td: TensorDict) -> TensorDict:
        td = self.expert(td)
        action = td.get("action")
        td.set(EXPERT_ACTION, action)
        shift = torch.zeros_like(action)
        moving = action[..., :3].abs().amax(-1, keepdim=True) > 0  # a hold stays a hold (no drift to correct)
        shift[..., :3] = self.noise[self.step] * moving
        self.step += 1
        td.set("action", (action + shift).clamp(-1, 1))
        return td


_ENVS: dict = {}


def _collect_one(job: tuple) -> dict:
    """Worker: collect and write one episode shard; returns its summary."""
    import envs

    task, task_id, index, seed, path, cfg = job
    key = (task, cfg["image_size"], cfg["wrist_camera"], cfg["memoryless"], cfg.get("oracle_dir"))
    if envs.is_dmc(task):  # a dm-control env per episode: it takes the seed from its queue
        from envs.dmc import make_dmc
        from mvla_rl.baselines.sb3_oracle import OracleExpert

        if not cfg.get("oracle_dir"):
            raise ValueError(f"{task} is a dm-control task: its demos need oracle_dir (a trained SB3 oracle)")
        if key not in _ENVS:
            _ENVS[key] = (None, OracleExpert(Path(cfg["oracle_dir"]) / f"{task}.zip"))
        env = make_dmc(task, image_size=cfg["image_size"], episode_seeds=[seed])
        expert = _ENVS[key][1]
    else:
        if key not in _ENVS:  # one env per settings in a process (tests collect several datasets)
            env = envs.make(task, image_size=cfg["image_size"], wrist_camera=cfg["wrist_camera"])
            _ENVS[key] = (env, envs.make_expert(task, memoryless=cfg["memoryless"]))
        env, expert = _ENVS[key]
    noise = cfg.get("action_noise", 0.0), cfg.get("noise_correlation", 0.0)
    frames = record_episode(env, expert, seed, envs.max_steps(task), *noise)
    n = frames.shape[0]
    frames.set("task_id", torch.full((n,), task_id, dtype=torch.int64))
    write_memmap(frames, Path(path))
    return _summary(task, index, seed, frames)


def _summary(task: str, index: int, seed: int, frames: TensorDict) -> dict:
    return {
        "task": task,
        "index": index,
        "seed": seed,
        "length": int(frames.shape[0]),
        "success": bool(frames["success"].any()),
        "score": float(frames["score"][-1]),
    }


def _shard(root: Path, task: str, index: int) -> Path:
    return root / "episodes" / task / f"{index:06d}"


def collect_demos(cfg: DemoConfig, progress: bool = True, limit: int | None = None) -> Path:
    """Collect (or finish collecting) the dataset ``cfg`` describes; returns its path.

    Finished episodes already on disk are kept, so a killed run resumes where it
    stopped. ``limit`` stops after that many new episodes (for tests of resuming).
    """
    root = Path(cfg.out_dir)
    root.mkdir(parents=True, exist_ok=True)
    config_path = root / "config.json"
    if config_path.exists():
        old = json.loads(config_path.read_text())
        if old.get("task_versions", {}) != cfg.identity().get("task_versions", {}):
            raise ValueError(
                f"{root} holds demos of other task versions ({old.get('task_versions', {})}; the suite's: "
                f"{cfg.identity().get('task_versions', {})}, unmarked: v0): collect into another out_dir"
            )
        if old != cfg.identity():
            raise ValueError(
                f"{root} holds a dataset made with other settings ({old}); "
                f"use another out_dir or the same settings to resume"
            )
    else:
        write_json(config_path, cfg.identity())
    if (root / "card.json").exists() and (root / "frames").exists():
        return root
    remove_partial(root)

    jobs = []
    for task_id, task in enumerate(cfg.tasks):
        for i in range(cfg.episodes):
            path = _shard(root, task, i)
            if path.exists() and not _intact(path):  # re-collected, never merged
                shutil.rmtree(path)
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True)
                jobs.append((task, task_id, i, episode_seed(cfg.seed, task, i), str(path), cfg.identity()))
    if limit is not None:
        jobs = jobs[:limit]
    bar = tqdm(total=len(jobs), desc="episodes", disable=not progress, unit="ep")
    if cfg.workers > 1 and len(jobs) > 1:
        # an executor, not a Pool: a Pool replaces a worker that dies and waits for its
        # episode forever; an executor raises
        with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn")) as pool:
            try:
                for s in pool.map(_collect_one, jobs):
                    bar.update()
                    bar.set_postfix(success=s["success"])
            except BrokenProcessPool as e:
                raise RuntimeError(
                    f"a demo-collection worker process died ({e}); the episodes finished so far are "
                    "kept and a rerun collects the rest. From a script, call collect_demos under "
                    "`if __name__ == '__main__':` (the workers are spawned: each imports the main module)"
                ) from e
    else:
        for job in jobs:
            s = _collect_one(job)
            bar.update()
            bar.set_postfix(success=s["success"])
    bar.close()
    if limit is not None and any(
        not _shard(root, t, i).exists() for t in cfg.tasks for i in range(cfg.episodes)
    ):
        return root
    _consolidate(root, cfg)
    return root


def _intact(shard: Path) -> bool:
    """Whether a finished shard's files match its manifest (checksums included)."""
    try:
        verify_directory(shard, checksum=True)
    except DamagedDataError:
        return False
    return True


def _consolidate(root: Path, cfg: DemoConfig) -> None:
    """Join the episode shards into ``frames/`` and write the card (both atomically)."""

    shards = {
        (t, i): TensorDict.load_memmap(_shard(root, t, i)) for t in cfg.tasks for i in range(cfg.episodes)
    }
    sizes = {t: int(shards[(t, 0)]["privileged"].shape[-1]) for t in cfg.tasks}
    width = max(sizes.values())
    parts, episodes = [], []
    for task in cfg.tasks:
        for i in range(cfg.episodes):
            td = shards[(task, i)]
            episodes.append(_summary(task, i, episode_seed(cfg.seed, task, i), td))
            td = td.clone()
            priv = td.get("privileged")
            td.set("privileged", torch.nn.functional.pad(priv, (0, width - priv.shape[-1])))
            td.set("episode", torch.full((td.shape[0],), len(parts), dtype=torch.int64))
            parts.append(td)
    frames = torch.cat(parts)
    write_memmap(frames, root / "frames")
    rates = {t: float(np.mean([e["success"] for e in episodes if e["task"] == t])) for t in cfg.tasks}
    card = {
        "format": FORMAT,
        **cfg.identity(),
        "frames": int(frames.shape[0]),
        "num_episodes": len(episodes),
        "expert_success": rates,
        "privileged_size": sizes,
        "episodes": episodes,
        "keys": sorted("/".join(k) if isinstance(k, tuple) else k for k in frames.keys(True, True)),
    }
    write_card(root, card)


def write_card(root: Path, card: dict) -> None:
    """The card, sealed with the digest of ``frames/``'s manifest (written last: a dataset
    without a card is unfinished)."""
    card = {**card, "frames_manifest": file_digest(Path(root) / "frames" / MANIFEST)}
    write_json(Path(root) / "card.json", card)


class DemoDataset:
    """A finished dataset directory: frames as a memory-mapped TensorDict, plus the card."""

    def __init__(self, path: str | Path, checksum: bool = True):
        """Open a finished dataset, checking its files first: sizes always, checksums
        unless ``checksum=False`` (a damaged file is named, and never read)."""
        self.path = Path(path)
        card = self.path / "card.json"
        frames = self.path / "frames"
        if not card.exists() or not frames.exists():
            raise FileNotFoundError(
                f"{self.path} is not a finished demo dataset (card.json and frames/ are written last; "
                f"rerun collect_demos with the same settings to finish it)"
            )
        try:
            self.card = json.loads(card.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{card} is corrupt: {e}") from e
        if not isinstance(self.card, dict) or self.card.get("format") != FORMAT:
            found = self.card.get("format") if isinstance(self.card, dict) else type(self.card).__name__
            raise ValueError(f"{self.path}: unknown dataset format {found!r}")
        if "frames_manifest" not in self.card:
            raise ValueError(
                f"{self.path} was made before datasets carried checksums: collect it again "
                "(collect_demos with the same settings into a new out_dir)"
            )
        check_task_versions(self.path, self.card)
        verify_directory(frames, checksum=checksum)
        if file_digest(frames / MANIFEST) != self.card["frames_manifest"]:
            raise DamagedDataError(f"{frames / MANIFEST} does not belong to {card}: the dataset was altered")
        try:
            self.frames = TensorDict.load_memmap(frames)
        except (RuntimeError, ValueError, OSError, KeyError) as e:
            raise ValueError(f"{self.path} is corrupt: {e}") from e
        if self.frames.shape[0] != self.card["frames"]:
            raise ValueError(
                f"{self.path} is corrupt: card says {self.card['frames']} frames, "
                f"frames/ holds {self.frames.shape[0]}"
            )

    def __len__(self) -> int:
        return self.frames.shape[0]

    @property
    def tasks(self) -> list[str]:
        return self.card["tasks"]

    def episode(self, i: int) -> TensorDict:
        return self.frames[self.frames["episode"] == i]

    def replay_buffer(self, **kwargs) -> TensorDictReplayBuffer:
        """A TorchRL replay buffer over the frames (pass ``sampler=``, ``batch_size=``)."""
        return TensorDictReplayBuffer(storage=TensorStorage(self.frames), **kwargs)

    def content_hash(self) -> str:
        """SHA-256 of the card, which seals the manifest of every file's checksum: equal
        datasets, equal hash (cheap: no data is read)."""
        return hashlib.sha256((self.path / "card.json").read_bytes()).hexdigest()
