"""Adapting the latent video world model on demonstrations (the loop ``train_world_model.py`` runs).

Two stages, as latent diffusion models are trained. For ``vae_steps`` the autoencoder alone
learns to reconstruct the frames; then it is frozen, every dataset frame is encoded once,
and the UNet alone learns the x0-reconstruction loss on those latents (no autoencoder in
the step: 0.33 s against 1.32 s for an autoencoder step at 64 px, batch 16, on a 2-core
CPU). One step reads a batch of training clips: a frame, its
``past_frames`` before it, its next K frames every ``stride`` steps.

Held-out clips (episode id % ``held_out_every`` == 0) give PSNR, SSIM and optical-flow
end-point error of the imagined futures with 1 and with full denoising, beside the
"copy the current frame" baseline, and a figure of true vs imagined futures (paper
Fig. 11). ``checkpoint.pt`` (atomic) holds the weights, optimiser, step and RNG: a
rerun resumes exactly and refuses other settings. Under ``torchrun`` each rank trains
on its own shard of the training episodes and DDP averages the gradients.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from mvla_rl.config import WorldModelConfig
from mvla_rl.data.atomic import write_json
from mvla_rl.data.demos import DemoDataset
from mvla_rl.data.sampling import history_indices
from mvla_rl.evaluation.video import write_png
from mvla_rl.imagination.metrics import flow_epe, future_clips, mse, psnr_of_mse, ssim
from mvla_rl.imagination.pipeline import WorldModelPipeline
from mvla_rl.imagination.world_model import LatentVideoWorldModel
from mvla_rl.schema import check_types
from mvla_rl.training import distributed
from mvla_rl.training.checkpoint import load_checkpoint, make_logger, save_checkpoint
from mvla_rl.training.optim import adamw


@dataclass
class WorldModelTrainConfig:
    dataset: str = "data/demo"
    model: WorldModelConfig = field(default_factory=WorldModelConfig)  # image_size None: the dataset's
    stride: int = 1  # steps between imagined frames
    steps: int = 1500
    vae_steps: int = 200  # the autoencoder alone first; then it is frozen and the UNet trains on its latents
    batch: int = 16  # clips per step and rank
    lr: float = 1e-3
    seed: int = 0
    held_out_every: int = 5  # episodes whose id % held_out_every == 0 are held out for the metrics
    eval_clips: int = 24  # held-out clips per task (a task of short episodes is not crowded out)
    eval_steps_full: int = 10  # "full" denoising for the metrics and figure (1 step is the policy's)
    checkpoint_every: int = 100
    resume: bool = True
    progress: bool = True
    logger: str = "csv"  # csv | tensorboard
    out_dir: str = "runs/world_model"

    def __post_init__(self) -> None:
        if isinstance(self.model, dict):
            self.model = WorldModelConfig(**self.model)
        check_types(self)
        for name, low in {"stride": 1, "steps": 0, "vae_steps": 0, "batch": 1, "held_out_every": 1}.items():
            if getattr(self, name) < low:
                raise ValueError(f"{name}={getattr(self, name)} must be >= {low}")
        if self.lr <= 0:
            raise ValueError(f"lr={self.lr} must be > 0")


_RESUMABLE = {
    "steps",
    "resume",
    "progress",
    "logger",
    "out_dir",
    "checkpoint_every",
    "eval_clips",
    "eval_steps_full",
}


class WorldModelLoss(nn.Module):
    """``forward(current, future, instructions) -> loss``. Stage 1 (``instructions`` None):
    the autoencoder loss on uint8 frames, current [B, 3, H, W] and future [B, K, 3, H, W].
    Stage 2: the UNet's x0 loss on the frozen autoencoder's latents, current the
    conditioning [B, (P+1) C, h, w] and future [B, K, C, h, w]. A module, so that DDP
    synchronises its gradients."""

    def __init__(self, world_model: LatentVideoWorldModel):
        super().__init__()
        self.world_model = world_model

    def forward(self, current: Tensor, future: Tensor, instructions: list[str] | None = None) -> Tensor:
        if instructions is None:
            return self.world_model.vae_loss(torch.cat([current[:, None], future], 1))
        return self.world_model.latent_loss(current, future, instructions)


@torch.no_grad()
def encode_frames(wm: LatentVideoWorldModel, images: Tensor, chunk: int = 256) -> Tensor:
    """Latents [N, C, h, w] of uint8 frames [N, 3, H, W], in chunks (the frozen autoencoder's
    posterior means: what stage 2 trains the UNet on, computed once)."""
    return torch.cat([wm.encode(images[i : i + chunk]) for i in range(0, len(images), chunk)])


def _hwc(x: Tensor) -> np.ndarray:
    """[..., 3, H, W] uint8 or float in [0, 1] -> uint8 [..., H, W, 3]."""
    if x.is_floating_point():
        x = (x.clamp(0, 1) * 255).round().to(torch.uint8)
    return x.movedim(-3, -1).numpy()


# what evaluate_world_model scores, each against the true future: the policy's one denoising
# step, full denoising, copying the current frame, and the true future's latents decoded
PREDICTORS = ("world_model_1_step", "world_model_full", "copy_current_frame", "true_future_latents")


@torch.no_grad()
def evaluate_world_model(
    wm: LatentVideoWorldModel,
    images: Tensor,
    history: Tensor,
    texts: list[str],
    current: np.ndarray,
    future: np.ndarray,
    full_steps: int,
    seed: int,
    tasks: list[str] | None = None,
) -> tuple[dict[str, Any], np.ndarray]:
    """Mean MSE, PSNR (of the mean MSE), SSIM and flow EPE over the clips ``current [M]``,
    ``future [M, K]`` for 1 and ``full_steps`` denoising steps, for copying the current
    frame, and for the true future's latents decoded as an imagined change (the limit the
    autoencoder sets); with ``tasks`` (each clip's task), the same per task under
    ``"per_task"``; and a figure (rows true / 1 step / full, for the first two clips)."""
    buckets: dict[str, dict[str, list[float]]] = {n: {"mse": [], "ssim": [], "epe": []} for n in PREDICTORS}
    gen = torch.Generator().manual_seed(seed)
    rows = []
    wm.eval()
    pipe = WorldModelPipeline(wm)
    for i, f in zip(current, future, strict=True):
        frames = images[history[i]][None]
        one = _hwc(pipe.imagine(frames, [texts[i]], steps=1, generator=gen)[0])
        many = _hwc(pipe.imagine(frames, [texts[i]], steps=full_steps, generator=gen)[0])
        limit = _hwc(pipe.reconstruct_future(frames, images[torch.as_tensor(f)][None])[0])
        true, cur = _hwc(images[torch.as_tensor(f)]), _hwc(images[i])
        for name, pred in zip(buckets, (one, many, np.repeat(cur[None], len(true), 0), limit), strict=True):
            buckets[name]["mse"].append(mse(true, pred))
            buckets[name]["ssim"].append(ssim(true, pred))
            buckets[name]["epe"].append(flow_epe(cur, true, pred))
        if len(rows) < 2:
            rows.append(np.concatenate([np.concatenate(list(x), 1) for x in (true, one, many)], 0))

    def summarise(keep: np.ndarray) -> dict[str, dict[str, float]]:
        out = {}
        for name, b in buckets.items():
            m = {k: float(np.mean(np.asarray(v)[keep])) for k, v in b.items()}
            m["psnr"] = psnr_of_mse(m["mse"])  # PSNR of the mean MSE: clips with a static future stay finite
            out[name] = m
        return out

    summary: dict[str, Any] = summarise(np.ones(len(current), dtype=bool))
    if tasks is not None:
        labels = np.asarray(tasks)
        summary["per_task"] = {t: summarise(labels == t) for t in dict.fromkeys(tasks)}
    return summary, np.concatenate(rows, 0)


def clips_per_task(task: np.ndarray, per_task: int, seed: int) -> np.ndarray:
    """Indices into the held-out clips (``task [M]``, each clip's task id): up to ``per_task``
    of each task, drawn at random, in task order. Drawn from all clips at once, a task of
    short episodes (InterceptMedium's 7 frames against ConveyorPickMid's 160) would get none."""
    rng = np.random.default_rng(seed)
    return np.concatenate(
        [rng.permutation(np.flatnonzero(task == t))[:per_task] for t in np.unique(task)]
        or [np.zeros(0, dtype=np.int64)]
    )


def adapt_world_model(cfg: WorldModelTrainConfig) -> dict[str, Any]:
    """Train (or resume) on ``cfg.dataset``; write ``checkpoint.pt``, ``metrics.json`` and
    ``imagined_futures.png`` to ``cfg.out_dir``; return the metrics (rank 0)."""
    rank, size = distributed.setup(torch.device("cpu"))
    torch.manual_seed(cfg.seed)  # the same initial weights on every rank
    ds = DemoDataset(cfg.dataset)
    images = ds.frames["observation", "image"].contiguous()
    texts = ds.frames["language_instruction"].tolist()
    episode, step = ds.frames["episode"].numpy(), ds.frames["step"].numpy()
    if cfg.model.image_size not in (None, images.shape[-1]):
        raise ValueError(
            f"model.image_size={cfg.model.image_size} but {cfg.dataset} holds {images.shape[-1]} px "
            "frames: leave it unset (None) or collect demos at that size"
        )
    mcfg = dataclasses.replace(cfg.model, image_size=images.shape[-1])
    history = history_indices(ds.frames["episode"], mcfg.past_frames + 1)  # [N, P+1], oldest first
    current, future = future_clips(episode, step, mcfg.horizon, cfg.stride)
    held = episode[current] % cfg.held_out_every == 0
    mine = ~held & (episode[current] % size == rank)  # this rank's training episodes
    train_cur, train_fut = torch.as_tensor(current[mine]), torch.as_tensor(future[mine])
    task_id = ds.frames["task_id"].numpy()
    pick = clips_per_task(task_id[current[held]], cfg.eval_clips, cfg.seed)
    eval_cur, eval_fut = current[held][pick], future[held][pick]
    if len(train_cur) == 0 or len(eval_cur) == 0:
        raise ValueError(
            f"{cfg.dataset}: too few episodes for a train / held-out split of {mcfg.horizon}-frame "
            f"future clips (held_out_every={cfg.held_out_every}, ranks={size})"
        )

    wm = LatentVideoWorldModel(mcfg)
    opt = adamw(wm.parameters(), lr=cfg.lr)
    out = Path(cfg.out_dir)
    ckpt = out / ("checkpoint.pt" if rank == 0 else f"checkpoint.rank{rank}.pt")
    recipe = {k: v for k, v in asdict(cfg).items() if k not in _RESUMABLE} | {"model": asdict(mcfg)}
    recipe = json.loads(json.dumps(recipe))  # tuples and lists alike, from Python or from hydra
    start, elapsed = 0, 0.0
    if cfg.resume and ckpt.exists():
        meta = load_checkpoint(ckpt, recipe, model=wm, optimizer=opt)
        start, elapsed = meta["step"], meta["seconds"]
    elif size > 1:
        torch.manual_seed(cfg.seed + rank)  # each rank its own batches and noise
    loss_fn = distributed.wrap(WorldModelLoss(wm), torch.device("cpu"), find_unused_parameters=True)
    logger = make_logger(cfg.logger, out, "world_model", start) if rank == 0 else None
    bar = tqdm(
        range(start, cfg.steps), initial=start, total=cfg.steps, desc="world model", disable=not cfg.progress
    )
    t0 = time.perf_counter()
    wm.train()
    latents = None
    for it in bar:
        idx = torch.randint(0, len(train_cur), (cfg.batch,))
        cur = train_cur[idx]
        if it < cfg.vae_steps:
            loss = loss_fn(images[cur], images[train_fut[idx]])
        else:
            if latents is None:  # the autoencoder is trained (and from now on gets no gradient)
                latents = encode_frames(wm, images)
            cond = latents[history[cur]].flatten(1, 2)
            loss = loss_fn(cond, latents[train_fut[idx]], [texts[i] for i in cur])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(wm.parameters(), 1.0)
        opt.step()
        if logger is not None and it % 10 == 0:
            logger.log_scalar("loss", loss.item(), step=it)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        if (it + 1) % cfg.checkpoint_every == 0 or it + 1 == cfg.steps:
            seconds = elapsed + time.perf_counter() - t0
            save_checkpoint(ckpt, model=wm, optimizer=opt, step=it + 1, seconds=seconds, recipe=recipe)
    bar.close()
    minutes = (elapsed + time.perf_counter() - t0) / 60
    distributed.cleanup()
    if rank > 0:
        return {"rank": rank, "steps": cfg.steps}
    task_of = [ds.tasks[int(i)] for i in task_id[eval_cur]]
    metrics, figure = evaluate_world_model(
        wm, images, history, texts, eval_cur, eval_fut, cfg.eval_steps_full, cfg.seed, task_of
    )
    results = {
        "dataset": cfg.dataset,
        "tasks": ds.tasks,
        "steps": cfg.steps,
        "past_frames": mcfg.past_frames,
        "horizon": mcfg.horizon,
        "train_minutes": minutes,
        "ranks": size,
        "held_out_clips": int(len(eval_cur)),
        **metrics,
    }
    write_json(out / "metrics.json", results)
    write_png(figure, out / "imagined_futures.png")
    return results
