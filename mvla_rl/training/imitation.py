"""Imitation training of a MemoryVLAPolicy on demo datasets (the loop ``train_imitation.py`` runs).

One optimiser step: the sampler gives frame indices [B, T] in time order; the batch
gathers each frame's image (its last k frames for frame-stack policies), augmented,
the instruction, the next ``chunk`` actions with a padding mask, ``is_init`` and the
episode step; ``policy.loss`` runs the memory in sequence mode. With ``stream``
sampling the bank's final state is carried (detached) into the next step.

AdamW (fused where it applies) with linear warm-up and a cosine (or constant) schedule, grad-norm clip, EMA
weights (``torch.optim.swa_utils``), bf16 autocast on GPU, optional ``torch.compile``.
``checkpoint.pt`` (atomic, every ``checkpoint_every`` steps and at the end) holds the
model, optimiser, scheduler, EMA, sampler position, carried memory and RNG, so
``resume`` continues exactly. Periodic evaluation uses validation seeds (neither demo
nor test seeds); the best EMA policy so far is kept in ``best/``, the last in ``final/``.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import NonTensorStack, TensorDict
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm import tqdm

from mvla_rl.config import PolicyConfig
from mvla_rl.data.atomic import write_json
from mvla_rl.data.demos import DemoDataset
from mvla_rl.data.sampling import (
    SAMPLERS,
    GroupSampler,
    chunk_indices,
    decision_choices,
    decision_frames,
    history_indices,
    keyframe_weights,
    next_decisions,
)
from mvla_rl.evaluation.selection import validation_success
from mvla_rl.keys import (
    CHOICE_KEY,
    CHUNK_KEY,
    FORESIGHT_AT_KEY,
    FORESIGHT_KEY,
    FORESIGHT_PAD_KEY,
    IMAGINATION_FEATURES_KEY,
    IMAGINATION_FRAMES_KEY,
)
from mvla_rl.policy import MemoryVLAPolicy
from mvla_rl.schema import check_types
from mvla_rl.training import distributed
from mvla_rl.training.augment import AugmentConfig, FrameAugmentation
from mvla_rl.training.checkpoint import load_checkpoint, make_logger, save_checkpoint
from mvla_rl.training.loss import DiffusionImitationLoss
from mvla_rl.training.memory_probe import MemoryProbe, emerged, held_out_episodes, retrieval_grad_norms
from mvla_rl.training.optim import adamw

PRESETS = ("reactive", "memoryvla", "memoryvla_pp", "lstm", "framestack4", "framestack8")


def policy_config(preset: str, overrides: dict[str, Any] | None = None) -> PolicyConfig:
    """A named method's config: ``reactive``, ``memoryvla``, ``memoryvla_pp``, ``lstm``, ``framestackK``."""
    overrides = dict(overrides or {})
    if preset.startswith("framestack") and preset[len("framestack") :].isdigit():
        return PolicyConfig.framestack(int(preset[len("framestack") :]), **overrides)
    if preset not in ("reactive", "memoryvla", "memoryvla_pp", "lstm"):
        raise ValueError(f"unknown policy preset {preset!r}: use one of {PRESETS} (or framestackK)")
    return getattr(PolicyConfig, preset)(**overrides)


def policy_for(table: FrameTable, preset: str, overrides: dict[str, Any]) -> MemoryVLAPolicy:
    """A fresh policy of ``preset`` sized and normalised for ``table``: its image size, its
    robot-state width, action (and state) bounds fitted from its frames; the last action
    dim is binarised at execution only if it is a binary gripper (-1 / +1) in the demos
    (the suite's; dm-control's torques are not)."""
    overrides = {k: dict(v) for k, v in overrides.items()}
    overrides.setdefault("vision", {}).setdefault("image_size", table.image_size)
    binary = bool(((table.action[:, -1] == 1) | (table.action[:, -1] == -1)).all())
    overrides.setdefault("execution", {}).setdefault("binarize_gripper", binary)
    pcfg = policy_config(preset, overrides)
    if pcfg.vision.image_size != table.image_size:
        raise ValueError(
            f"policy image_size {pcfg.vision.image_size} != dataset image size {table.image_size}"
        )
    if pcfg.proprio.enabled:
        if table.state is None:
            raise ValueError(
                "the datasets have no ('observation', 'state'): train with "
                "+overrides.proprio.enabled=false (images only)"
            )
        pcfg.proprio.dim = int(table.state.shape[-1])
    policy = MemoryVLAPolicy(pcfg)
    policy.normalizer.fit(table.action)
    if policy.proprio is not None:
        policy.state_normalizer.fit(table.state)
    return policy


@dataclass
class TrainConfig:
    # demo dataset directories; several: joint training
    datasets: list[str] = field(default_factory=lambda: ["data/demo"])
    policy: str = "memoryvla"
    overrides: dict = field(default_factory=dict)  # nested PolicyConfig fields
    world_model: str | None = None  # MemoryVLA++: checkpoint.pt of train_world_model.py
    feature_cache: bool = True  # MemoryVLA++ with a frozen world model: precompute its features once
    sampler: str = "group"  # group | stream
    batch: int = 4  # rows (groups / streams)
    window: int = 16  # frames per row
    steps: int = 2000  # optimiser steps
    # up-weight the frames where the expert's action changes (keyframe-focused imitation,
    # data.sampling.keyframe_weights); 0: uniform, the paper's loss
    keyframe_weight: float = 0.0
    # denser memory signal (departures from the paper's uniform sampling and loss; off by
    # default). Decision frames: each demo's first move after its opening hold, found from
    # the actions (data.sampling.decision_frames), where a memory task's cue decides the action
    decision_windows: bool = False  # a window with a decision frame also holds its episode's first frame
    decision_weight: float = 1.0  # loss weight of decision frames (times keyframe_weight's)
    # diffusion timesteps toward high noise (Beta(1.5, 1) over the schedule, as pi0's) for:
    # none (uniform, the paper) | decisions (decision frames only) | all
    noise_bias: Literal["none", "decisions", "all"] = "none"
    curriculum_task: str | None = None  # a curriculum: the task whose episodes the first steps draw
    # steps drawing curriculum_task alone, then every dataset's (0: none); streams start anew
    curriculum_steps: int = 0
    max_minutes: float = 0.0  # stop early when the wall-clock budget is spent (0: no budget)
    lr: float = 3e-4  # peak learning rate (AdamW)
    weight_decay: float = 0.01  # AdamW weight decay
    warmup: int = 100  # linear warm-up steps before the schedule
    schedule: str = "cosine"  # cosine | constant
    grad_clip: float = 1.0  # gradient-norm clip
    ema: float = 0.995  # 0 disables EMA
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    bf16: bool = True  # autocast on GPU only
    compile: bool = False  # torch.compile the policy modules the loss calls
    parallel: str = "ddp"  # under torchrun: ddp | fsdp (FSDP2 sharding of the policy; needs ema > 0)
    device: str = "auto"  # auto (CUDA if available) | cpu | cuda | cuda:N
    seed: int = 0  # seeds the model, the sampler and the diffusion draws
    checkpoint_every: int = 200  # steps between checkpoints (atomic; resume continues from the last)
    eval_every: int = 0  # 0: evaluate only at the end (if eval_episodes)
    eval_episodes: int = 0  # validation episodes per task for periodic evaluation / best checkpoint
    eval_envs: int = 10  # scenes stepped at once in periodic evaluation
    # the memory probe (training.memory_probe): replay held-out demos to their decision frames
    # and log the decision error, the attention on the first frame's entries and the gates
    probe_every: int = 0  # steps between probes (0: never); rows in out_dir/probes.json
    probe_episodes: int = 16  # held-out demo episodes the probe replays (kept out of training)
    probe_emergence: float = 0.5  # memory emerged: decision error below this fraction of guessing's
    resume: bool = True  # continue from out_dir/checkpoint.pt if there is one (false: start over)
    out_dir: str = "runs/imitation"  # checkpoint.pt, logs, final/ and best/
    logger: str = "csv"  # csv | tensorboard | wandb
    progress: bool = True  # a tqdm progress bar
    checksums: bool = True  # verify the datasets' checksums on open (false: their file sizes only)

    def __post_init__(self) -> None:
        if isinstance(self.augment, dict):
            self.augment = AugmentConfig(**self.augment)
        if isinstance(self.datasets, str):
            raise ValueError(f"datasets={self.datasets!r} must be a list: datasets=[{self.datasets}]")
        check_types(self)
        at_least = {"batch": 1, "window": 1, "eval_envs": 1, "checkpoint_every": 1, "steps": 0, "warmup": 0}
        for name, low in at_least.items():
            if getattr(self, name) < low:
                raise ValueError(f"{name}={getattr(self, name)} must be >= {low}")
        if self.lr <= 0:
            raise ValueError(f"lr={self.lr} must be > 0")
        if self.decision_weight < 0:
            raise ValueError(f"decision_weight={self.decision_weight} must be >= 0")
        if self.decision_windows and self.sampler != "group":
            raise ValueError("decision_windows=true samples groups: use sampler=group")
        if (self.curriculum_task is None) != (self.curriculum_steps == 0):
            raise ValueError(
                f"curriculum_task={self.curriculum_task!r} and curriculum_steps={self.curriculum_steps}: "
                "set both (the task to start on and for how many steps) or neither"
            )
        if self.curriculum_steps < 0:
            raise ValueError(f"curriculum_steps={self.curriculum_steps} must be >= 0")


class FrameTable:
    """The training view of one or more demo datasets, held in memory (small at 64 px)."""

    def __init__(self, paths: list[str], checksums: bool = True):
        if not paths:
            raise ValueError("no datasets given")
        parts, self.tasks, self.demo_seeds = [], [], set()
        self.content: list[str] = []  # each dataset's content hash (a resumed run checks them)
        offset = 0
        for path in paths:
            ds = DemoDataset(path, checksum=checksums)
            f = ds.frames
            part = {
                "image": f["observation", "image"].contiguous().clone(),
                "action": f["action"].contiguous().clone().float(),
                "state": f.get(("observation", "state"), None),
                "episode": f["episode"].contiguous().clone() + offset,
                "step": f["step"].contiguous().clone(),
            }
            part["text"] = f["language_instruction"].tolist()
            self.tasks += [t for t in ds.tasks if t not in self.tasks]
            to_table = torch.tensor([self.tasks.index(t) for t in ds.tasks])
            part["task"] = to_table[f["task_id"].long()]
            parts.append(part)
            offset = int(part["episode"].max()) + 1
            self.demo_seeds |= {e["seed"] for e in ds.card["episodes"]}
            self.content.append(ds.content_hash())
        sizes = {p["image"].shape[-1] for p in parts}
        if len(sizes) > 1:
            raise ValueError(f"datasets have different image sizes {sorted(sizes)}")
        self.image = torch.cat([p["image"] for p in parts])
        self.action = torch.cat([p["action"] for p in parts])
        self.episode = torch.cat([p["episode"] for p in parts])
        self.step = torch.cat([p["step"] for p in parts])
        self.task = torch.cat([p["task"] for p in parts])  # index into self.tasks [N]
        states = [p["state"] for p in parts]
        self.state = (  # robot state [N, S], or None where a dataset has none
            torch.cat([x.float() for x in states]) if all(x is not None for x in states) else None
        )
        self.text = [t for p in parts for t in p["text"]]
        self.image_size = int(self.image.shape[-1])
        self.paths = list(paths)
        self.features: list[torch.Tensor] | None = None  # imagination feature levels [N, K, C, H, W]

    def attach_features(self, imagination, progress: bool = True) -> None:
        """Precompute (or find) each dataset's imagination features and hold them here."""
        from mvla_rl.imagination.cache import load_features, precompute_features

        per_dataset = [
            load_features(precompute_features(p, imagination, progress=progress)) for p in self.paths
        ]
        self.features = [torch.cat([levels[i] for levels in per_dataset]) for i in range(len(per_dataset[0]))]

    def __len__(self) -> int:
        return self.image.shape[0]


def policy_inputs(batch: TensorDict) -> TensorDict:
    """A ``BatchBuilder`` batch without its training targets (the expert's chunk, its
    padding, the frames' steps and loss weights): what a policy call reads."""
    return batch.exclude(CHUNK_KEY[0], "action_is_pad", "step", "loss_weight")


class BatchBuilder:
    """Frame indices [B, T] + is_init [B, T] -> the TensorDict ``policy.loss`` reads."""

    def __init__(
        self,
        table: FrameTable,
        config: PolicyConfig,
        augment: FrameAugmentation | None,
        keyframe_weight: float = 0.0,
        decision_weight: float = 1.0,
        noise_bias: str = "none",
    ):
        """``keyframe_weight``, ``decision_weight``, ``noise_bias``: ``TrainConfig``'s."""
        if noise_bias not in ("none", "decisions", "all"):
            raise ValueError(f"unknown noise_bias {noise_bias!r}: use 'none', 'decisions' or 'all'")
        self.table = table
        self.decision = decision_frames(table.action, table.episode)
        weight = keyframe_weights(table.action, table.episode, keyframe_weight) if keyframe_weight else None
        if decision_weight != 1.0:
            weight = torch.ones(table.episode.shape[0]) if weight is None else weight
            weight = torch.where(self.decision, weight * decision_weight, weight)
        self.weight = weight
        self.noise_bias = noise_bias
        self.repeat, self.train_steps = config.action.repeat, config.action.train_steps
        self.chunk, self.pad = chunk_indices(table.episode, config.action.chunk)
        # per frame: its episode's decision frame if that is still ahead, else -1
        self.ahead = next_decisions(self.decision, table.episode) if config.action.foresight_weight else None
        self.context = config.action.foresight_context != "none"
        ac = config.action
        # per frame: which place its decision moves to (-1: not a decision frame)
        self.choice = (
            decision_choices(table.action, table.episode, ac.chunk, ac.choice_classes, table.task)
            if ac.choice_weight
            else None
        )
        k = config.vision.history
        self.history = history_indices(table.episode, k) if k > 1 else None
        im = config.imagination
        self.world_model_history = (
            history_indices(table.episode, im.world_model.past_frames + 1) if im.enabled else None
        )
        self.augment = augment

    def __call__(self, idx: torch.Tensor, is_init: torch.Tensor) -> TensorDict:
        b, t = idx.shape
        t_ = self.table
        if self.history is not None:  # [B, T, k, 3, H, W] -> channels-stacked [B, T, 3k, H, W]
            images = t_.image[self.history[idx]].flatten(2, 3)
        else:
            images = t_.image[idx]
        if self.augment is not None:
            images = self.augment(images)
        td = TensorDict(
            {
                "observation": {"image": images} | ({"state": t_.state[idx]} if t_.state is not None else {}),
                "is_init": is_init[..., None],
                "step": t_.step[idx],
                CHUNK_KEY: t_.action[self.chunk[idx]],
                "action_is_pad": self.pad[idx],
            },
            batch_size=[b, t],
        )
        if self.weight is not None:
            td.set("loss_weight", self.weight[idx])
        if self.ahead is not None:
            ahead = self.ahead[idx]
            at = ahead.clamp(min=0)
            td.set(FORESIGHT_KEY, t_.action[self.chunk[at]])
            td.set(FORESIGHT_PAD_KEY, self.pad[at] | (ahead < 0)[..., None])
            if self.context:  # where in the window that decision is (-1: not in it)
                match = (idx[:, None, :] == ahead[:, :, None]) & (ahead >= 0)[..., None]  # [B, T, T]
                td.set(FORESIGHT_AT_KEY, torch.where(match.any(-1), match.long().argmax(-1), -1))
        if self.choice is not None:
            td.set(CHOICE_KEY, self.choice[idx])
        if self.noise_bias != "none":
            td.set(("vla_action", "tau"), self.timesteps(idx))
        if t_.features is not None:
            td.set(
                IMAGINATION_FEATURES_KEY,
                TensorDict({f"f{i}": f[idx] for i, f in enumerate(t_.features)}, [b, t]),
            )
        elif self.world_model_history is not None:  # un-augmented, as the feature cache
            td.set(IMAGINATION_FRAMES_KEY, t_.image[self.world_model_history[idx]])
        texts = [[t_.text[j] for j in row] for row in idx.tolist()]
        td.set("language_instruction", NonTensorStack.from_list(texts))
        return td

    def timesteps(self, idx: torch.Tensor) -> torch.Tensor:
        """Diffusion timesteps [B, T, repeat] for the frames ``idx``: uniform, and drawn
        from Beta(1.5, 1) over the schedule (toward the noisy end, where the chunk alone
        cannot be recovered and the condition must say it) for the biased frames."""
        shape = (*idx.shape, self.repeat)
        tau = torch.randint(0, self.train_steps, shape)
        high = (torch.distributions.Beta(1.5, 1.0).sample(shape) * self.train_steps).long()
        biased = (
            self.decision[idx] if self.noise_bias == "decisions" else torch.ones(idx.shape, dtype=torch.bool)
        )
        return torch.where(biased[..., None], high.clamp(max=self.train_steps - 1), tau)


PROBES_FILE = "probes.json"  # the memory probe's rows, in the run directory


# settings a resumed run may change: how long, where it reports, on what hardware
_RESUMABLE = {
    "steps",
    "max_minutes",
    "resume",
    "progress",
    "logger",
    "device",
    "compile",
    "out_dir",
    "checkpoint_every",
    "eval_every",
    "eval_episodes",
    "eval_envs",
    "checksums",
    "probe_emergence",
}


def training_identity(cfg: TrainConfig | None = None) -> dict[str, Any]:
    """The settings a checkpoint was trained with that a resumed run must share (of the
    defaults without ``cfg``: what a checkpoint that predates a setting is read with)."""
    return {k: v for k, v in asdict(cfg or TrainConfig()).items() if k not in _RESUMABLE}


def lr_lambda(cfg: TrainConfig):
    def factor(step: int) -> float:
        if step < cfg.warmup:
            return (step + 1) / cfg.warmup
        if cfg.schedule == "constant":
            return 1.0
        progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    if cfg.schedule not in ("cosine", "constant"):
        raise ValueError(f"unknown schedule {cfg.schedule!r}: use 'cosine' or 'constant'")
    return factor


def best_checkpoint(out_dir: str | Path) -> Path:
    """A training run's best checkpoint by its own validation: ``best/`` (validated with
    the policy's own execution) if it was validated, else ``final/``. The benchmark tests
    whichever of the two validates best with its protocol instead (``select_execution``)."""
    out_dir = Path(out_dir)
    for name in ("best", "final"):
        if (out_dir / name).is_dir():
            return out_dir / name
    raise FileNotFoundError(f"{out_dir}: no best/ or final/ checkpoint (is it a training run's directory?)")


def compile_for_training(policy: MemoryVLAPolicy) -> list[torch.nn.Module]:
    """``torch.compile`` the modules ``policy.loss`` calls that carry its compute: the
    encoder (vision towers, bottleneck, LM) and the DiT. The action expert itself has no
    forward (its ``loss`` calls the DiT), so it is the DiT that is compiled. On a 2-core CPU
    it does not pay (the compile takes minutes and the step is no faster): off by default."""
    modules = [policy.encoder, policy.expert.model]
    for module in modules:
        module.compile()
    return modules


def train(cfg: TrainConfig) -> dict:
    """Train (or resume) per ``cfg``; returns a summary. Writes ``cfg.out_dir``."""
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {cfg.sampler!r}: use one of {sorted(SAMPLERS)}")
    device = torch.device(
        ("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device
    )
    distributed.check_parallel(cfg.parallel)  # before any data is read
    if cfg.parallel == "fsdp" and not cfg.ema:
        raise ValueError(
            "parallel=fsdp needs ema > 0: the EMA copy is the full policy that rank 0 validates "
            "and saves while the trained one is sharded over the ranks"
        )
    rank, size = distributed.setup(device)
    if size > 1 and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    table = FrameTable(list(cfg.datasets), cfg.checksums)
    policy = policy_for(table, cfg.policy, dict(cfg.overrides)).to(device)
    pcfg = policy.config
    if policy.imagination is not None and cfg.world_model:
        wm_state = torch.load(cfg.world_model, map_location="cpu", weights_only=False)["model"]
        policy.imagination.world_model.load_state_dict(wm_state)
    if policy.imagination is not None and not pcfg.imagination.trainable_world_model and cfg.feature_cache:
        table.attach_features(policy.imagination, cfg.progress)  # the frozen world model runs once per frame
    augment = FrameAugmentation(cfg.augment, table.image_size) if cfg.augment.enabled else None
    build = BatchBuilder(table, pcfg, augment, cfg.keyframe_weight, cfg.decision_weight, cfg.noise_bias)
    frames = distributed.shard(table.episode, rank, size)  # this rank's episodes (all of them alone)
    probe, probe_rows = None, []
    if cfg.probe_every:
        held = held_out_episodes(table.action, table.episode, cfg.probe_episodes)
        frames = frames[~torch.isin(table.episode[frames], held)]
        probe = MemoryProbe(build, held)

    def sampler_over(rows: torch.Tensor):  # a sampler of windows over the frames ``rows``
        anchors = build.decision[rows] if cfg.decision_windows else None
        if cfg.sampler == "group":
            return GroupSampler(table.episode[rows], cfg.batch, cfg.window, cfg.seed + rank, anchors=anchors)
        return SAMPLERS[cfg.sampler](table.episode[rows], cfg.batch, cfg.window, cfg.seed + rank)

    sampler, warm = sampler_over(frames), None
    if cfg.curriculum_steps:
        if cfg.curriculum_task not in table.tasks:
            raise ValueError(
                f"curriculum_task={cfg.curriculum_task!r} is not in the datasets' tasks {table.tasks}"
            )
        warm_frames = frames[table.task[frames] == table.tasks.index(cfg.curriculum_task)]
        if len(warm_frames) == 0:
            raise ValueError(f"curriculum_task={cfg.curriculum_task!r} has no training frames on this rank")
        warm = sampler_over(warm_frames)
    ema = (  # made before FSDP shards the policy: a full copy
        AveragedModel(policy, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema), use_buffers=True)
        if cfg.ema
        else None
    )
    if cfg.compile:
        compile_for_training(policy)
    loss_fn = distributed.wrap(DiffusionImitationLoss(policy), device, parallel=cfg.parallel)
    params = [p for p in policy.parameters() if p.requires_grad]  # FSDP's shards after wrap
    opt = adamw(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(cfg))
    ckpt = out / ("checkpoint.pt" if rank == 0 else f"checkpoint.rank{rank}.pt")
    start, elapsed, best, carry = 0, 0.0, -1.0, None
    targets = {"model": policy, "optimizer": opt, "scheduler": sched}  # what a checkpoint restores
    if ema is not None:
        targets["ema"] = ema
    recipe = {**training_identity(cfg), "datasets_content": table.content}
    if cfg.resume and ckpt.exists():
        meta = load_checkpoint(ckpt, recipe, training_identity(), **targets)
        sampler.load_state_dict(meta["sampler"])
        if warm is not None:
            warm.load_state_dict(meta["curriculum_sampler"])
        start, elapsed, best, carry = meta["step"], meta["seconds"], meta["best"], meta["carry"]
        carry = TensorDict(carry, batch_size=[cfg.batch]).to(device) if carry is not None else None
        if probe is not None and (out / PROBES_FILE).exists():  # the probes up to the checkpoint
            probe_rows = [
                r for r in json.loads((out / PROBES_FILE).read_text())["rows"] if r["step"] <= start
            ]
    if size > 1 and start == 0:
        torch.manual_seed(cfg.seed + rank)  # each rank its own augmentation and diffusion draws
    logger = make_logger(cfg.logger, out, "imitation", start) if rank == 0 else None
    final_policy = ema.module if ema is not None else policy

    def save(step: int, seconds: float) -> None:
        save_checkpoint(
            ckpt,
            **targets,
            sampler=sampler.state_dict(),
            curriculum_sampler=warm.state_dict() if warm is not None else None,
            step=step,
            seconds=seconds,
            best=best,
            carry=carry.cpu().to_dict() if carry is not None else None,
            recipe=recipe,
        )

    bar = tqdm(
        range(start, cfg.steps), initial=start, total=cfg.steps, desc=cfg.policy, disable=not cfg.progress
    )
    t0 = time.perf_counter()
    step = start - 1  # the last step done (none if already finished)
    policy.train()
    for step in bar:
        source, pool = (
            (warm, warm_frames) if warm is not None and step < cfg.curriculum_steps else (sampler, frames)
        )
        idx, is_init = source.sample()
        batch = build(pool[idx], is_init).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16 and device.type == "cuda"):
            losses = loss_fn(batch, carry if cfg.sampler == "stream" else None)
        loss, final = losses["loss_diffusion"], losses.get("final_state", None)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        sched.step()
        if ema is not None:
            with distributed.gathered(loss_fn):
                ema.update_parameters(policy)
        if cfg.sampler == "stream" and final is not None:
            carry = final.detach()
        seconds = elapsed + time.perf_counter() - t0
        if step % 10 == 0:
            norm = float(distributed.full_value(grad_norm))  # on every rank: a collective under FSDP
            if logger is not None:
                logger.log_scalar("loss", loss.item(), step=step)
                logger.log_scalar("grad_norm", norm, step=step)
                logger.log_scalar("lr", sched.get_last_lr()[0], step=step)
                if cfg.parallel != "fsdp" or size == 1:  # (sharded gradients: not gathered here)
                    for name, value in retrieval_grad_norms(policy).items():
                        logger.log_scalar(f"grad_norm/retrieval_{name}", value, step=step)
                bar.set_postfix(
                    loss=f"{loss.item():.4f}",
                    steps_s=f"{(step + 1 - start) / (time.perf_counter() - t0):.2f}",
                )
        done = step + 1 == cfg.steps or bool(cfg.max_minutes and seconds >= cfg.max_minutes * 60)
        if size > 1 and cfg.max_minutes:  # every rank stops at the same step
            flag = torch.tensor([float(done)], device=device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            done = bool(flag.item())
        periodic = bool(cfg.eval_every) and (step + 1) % cfg.eval_every == 0
        if rank == 0 and cfg.eval_episodes and (periodic or done):
            rate = validation_success(
                final_policy, table.tasks, cfg.eval_episodes, cfg.eval_envs, table.demo_seeds
            )
            logger.log_scalar("val_success", rate, step=step)
            if rate > best:
                best = rate
                final_policy.save_pretrained(out / "best")
        if rank == 0 and probe is not None and ((step + 1) % cfg.probe_every == 0 or done):
            row = {"step": step + 1, **probe(final_policy)}
            probe_rows.append(row)
            for name, value in row.items():
                if name != "step":
                    logger.log_scalar(f"probe/{name}", value, step=step)
            write_json(
                out / PROBES_FILE,
                {"rows": probe_rows, "emerged_step": emerged(probe_rows, cfg.probe_emergence)},
            )
        if (step + 1) % cfg.checkpoint_every == 0 or done:
            save(step + 1, seconds)
        if done:
            break
    bar.close()
    seconds = elapsed + time.perf_counter() - t0
    distributed.cleanup()
    if rank > 0:
        return {"policy": cfg.policy, "steps": step + 1, "rank": rank}
    final_policy.eval().save_pretrained(out / "final")
    summary = {
        "policy": cfg.policy,
        "steps": step + 1,
        "train_minutes": seconds / 60,
        "best_val_success": best if best >= 0 else None,
        "memory_emerged_step": emerged(probe_rows, cfg.probe_emergence) if probe is not None else None,
        "tasks": table.tasks,
        "datasets": list(cfg.datasets),
        "frames": len(table),
        "parameters": sum(p.numel() for p in policy.parameters()),
    }
    write_json(out / "summary.json", summary)
    return summary
