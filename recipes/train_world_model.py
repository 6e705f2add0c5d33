"""Adapt the latent video world model on demonstrations; report PSNR / SSIM / flow EPE on
held-out episodes beside the "copy the current frame" baseline; save a figure of true vs
imagined futures with 1 and with full denoising steps.

    python recipes/train_world_model.py dataset=data/demos/ConveyorPickMid_s0_n50
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig
from torchrl.record.loggers import CSVLogger
from tqdm import tqdm

from mvla_rl.data import DemoDataset
from mvla_rl.data.atomic import write_json
from mvla_rl.data.sampling import history_indices
from mvla_rl.evaluation.video import write_png
from mvla_rl.imagination.metrics import flow_epe, future_clips, mse, psnr_of_mse, ssim
from mvla_rl.imagination.world_model import LatentVideoWorldModel, WorldModelConfig
from mvla_rl.training.checkpoint import load_checkpoint, save_checkpoint


def hwc(x: torch.Tensor) -> np.ndarray:
    """[..., 3, H, W] uint8 or float in [0, 1] -> uint8 [..., H, W, 3]."""
    if x.is_floating_point():
        x = (x.clamp(0, 1) * 255).round().to(torch.uint8)
    return x.movedim(-3, -1).numpy()


def evaluate(wm, images, history, texts, current, future, cfg) -> tuple[dict, list]:
    rows, scores = [], {k: [] for k in ("mse", "ssim", "epe")}
    copy = {k: [] for k in scores}
    full = {k: [] for k in scores}
    gen = torch.Generator().manual_seed(cfg.seed)
    wm.eval()
    for i, f in zip(current, future, strict=True):
        cur, true = images[i : i + 1], images[f][None]
        frames = images[history[i]][None]  # the last P+1 frames, the world model's input
        with torch.no_grad():
            one = wm.imagine(frames, [texts[i]], steps=1, generator=gen)
            many = wm.imagine(frames, [texts[i]], steps=cfg.eval_steps_full, generator=gen)
        t, c = hwc(true[0]), hwc(cur[0])
        for pred, bucket in (
            (hwc(one[0]), scores),
            (hwc(many[0]), full),
            (np.repeat(c[None], len(t), 0), copy),
        ):
            bucket["mse"].append(mse(t, pred))
            bucket["ssim"].append(ssim(t, pred))
            bucket["epe"].append(flow_epe(c, t, pred))
        if len(rows) < 2:
            rows.append(
                np.concatenate(
                    [
                        np.concatenate(list(t), 1),
                        np.concatenate(list(hwc(one[0])), 1),
                        np.concatenate(list(hwc(many[0])), 1),
                    ],
                    0,
                )
            )
    wm.train()
    summary = {}
    for name, b in (("world_model_1_step", scores), ("world_model_full", full), ("copy_current_frame", copy)):
        m = {k: float(np.mean(v)) for k, v in b.items()}
        m["psnr"] = psnr_of_mse(m["mse"])  # PSNR of the mean MSE: clips with a static future stay finite
        summary[name] = m
    return summary, rows


@hydra.main(config_path="configs", config_name="train_world_model", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    ds = DemoDataset(cfg.dataset)
    images = ds.frames["observation", "image"].contiguous()
    texts = ds.frames["language_instruction"].tolist()
    episode, step = ds.frames["episode"].numpy(), ds.frames["step"].numpy()
    history = history_indices(ds.frames["episode"], cfg.past_frames + 1)  # [N, P+1], oldest first
    current, future = future_clips(episode, step, cfg.horizon, cfg.stride)
    held = episode[current] % cfg.held_out_every == 0
    train_cur, train_fut = current[~held], future[~held]
    pick = np.random.default_rng(cfg.seed).permutation(held.sum())[: cfg.eval_clips]
    eval_cur, eval_fut = current[held][pick], future[held][pick]
    if len(train_cur) == 0 or len(eval_cur) == 0:
        raise ValueError(f"{cfg.dataset}: too few episodes for a train / held-out split of future clips")

    wm = LatentVideoWorldModel(
        WorldModelConfig(horizon=cfg.horizon, image_size=images.shape[-1], past_frames=cfg.past_frames)
    )
    opt = torch.optim.AdamW(wm.parameters(), lr=cfg.lr)
    out = Path(cfg.out_dir)
    ckpt = out / "checkpoint.pt"
    start, elapsed = 0, 0.0
    if cfg.resume and ckpt.exists():
        meta = load_checkpoint(ckpt, model=wm, optimizer=opt)
        start, elapsed = meta["step"], meta["seconds"]
        print(f"resumed at step {start}")
    logger = CSVLogger(exp_name="world_model", log_dir=str(out))
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc="world model")
    t0 = time.perf_counter()
    for it in bar:
        idx = torch.randint(0, len(train_cur), (cfg.batch,))
        cur, fut = images[train_cur[idx]], images[torch.as_tensor(train_fut[idx])]
        loss = wm.vae_loss(torch.cat([cur[:, None], fut], 1))
        if it >= cfg.vae_steps:
            frames = images[history[torch.as_tensor(train_cur[idx])]]
            loss = loss + wm.loss(frames, fut, [texts[i] for i in train_cur[idx]])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(wm.parameters(), 1.0)
        opt.step()
        bar.set_postfix(loss=f"{loss.item():.4f}")
        logger.log_scalar("loss", loss.item(), step=it)
        if (it + 1) % cfg.checkpoint_every == 0 or it + 1 == cfg.steps:
            save_checkpoint(
                ckpt, model=wm, optimizer=opt, step=it + 1, seconds=elapsed + time.perf_counter() - t0
            )
    minutes = (elapsed + time.perf_counter() - t0) / 60
    metrics, rows = evaluate(wm, images, history, texts, eval_cur, eval_fut, cfg)
    results = {
        "dataset": cfg.dataset,
        "tasks": ds.tasks,
        "steps": cfg.steps,
        "past_frames": cfg.past_frames,
        "train_minutes": minutes,
        "held_out_clips": int(len(eval_cur)),
        **metrics,
    }
    write_json(out / "metrics.json", results)
    write_png(np.concatenate(rows, 0), out / "imagined_futures.png")
    for name, m in metrics.items():
        print(f"{name:20s} PSNR {m['psnr']:6.2f}  SSIM {m['ssim']:.3f}  flow EPE {m['epe']:.3f} px")
    print(
        f"{minutes:.1f} min; wrote {out / 'metrics.json'} and {out / 'imagined_futures.png'} "
        "(rows: true future, 1 step, full denoising)"
    )


if __name__ == "__main__":
    main()
