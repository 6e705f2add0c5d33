"""Imagination features precomputed beside a demo dataset.

The world model is frozen and its noise is seeded and shared by the rows of a batch,
so the multi-scale UNet features of a dataset frame never change: computing them once
(``precompute_features``) lets MemoryVLA++ imitation train its FPN, former and
integration without running the world model per step. The cache lives at
``<dataset>/imagination_features/<key>/`` (an atomic memory-mapped TensorDict
``{"f0": [N, K, C, H, W], ...}`` plus ``meta.json``); ``key`` is a hash of the world
model's weights and of the settings that change the features, so a different world
model or denoising setting never reads a stale cache.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm import tqdm

from mvla_rl.data.atomic import DamagedDataError, verify_directory, write_json, write_memmap
from mvla_rl.data.demos import DemoDataset
from mvla_rl.data.sampling import history_indices
from mvla_rl.imagination.module import LatentImagination
from mvla_rl.keys import IMAGINATION_FEATURES_KEY


def cache_key(imagination: LatentImagination) -> str:
    h = hashlib.sha256()
    cfg = imagination.cfg
    h.update(
        json.dumps(
            [cfg.world_model.horizon, cfg.denoise_steps, cfg.noise_seed, cfg.world_model.past_frames]
        ).encode()
    )
    for name, tensor in sorted(imagination.world_model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def cache_path(dataset: str | Path, imagination: LatentImagination) -> Path:
    return Path(dataset) / IMAGINATION_FEATURES_KEY / cache_key(imagination)


@torch.no_grad()
def precompute_features(
    dataset: str | Path, imagination: LatentImagination, batch: int = 64, progress: bool = True
) -> Path:
    """Compute (or find) the features of every frame of ``dataset``; returns the cache path."""
    path = cache_path(dataset, imagination)
    if (path / "meta.json").exists():
        try:
            verify_directory(path / "features", checksum=False)
            return path
        except DamagedDataError:  # a damaged cache is computed again, never read
            shutil.rmtree(path)
    frames = DemoDataset(dataset, checksum=False).frames
    images = frames["observation", "image"]
    history = history_indices(frames["episode"], imagination.cfg.world_model.past_frames + 1)  # [N, P+1]
    texts = frames["language_instruction"].tolist()
    device = next(imagination.parameters()).device
    parts: list[list[torch.Tensor]] = []
    for start in tqdm(range(0, len(texts), batch), desc="imagination features", disable=not progress):
        img = images[history[start : start + batch]].to(device)
        parts.append([f.cpu() for f in imagination.features(img, texts[start : start + batch])])
    feats = TensorDict(
        {f"f{i}": torch.cat([p[i] for p in parts]) for i in range(len(parts[0]))}, batch_size=[len(texts)]
    )
    write_memmap(feats, path / "features")
    write_json(path / "meta.json", {"frames": len(texts), "key": path.name, "levels": len(parts[0])})
    return path


def load_features(path: str | Path) -> list[torch.Tensor]:
    """The cached feature levels, coarse to fine, each [N, K, C, H, W] (memory-mapped)."""
    path = Path(path)
    meta = json.loads((path / "meta.json").read_text())
    verify_directory(path / "features", checksum=False)
    td = TensorDict.load_memmap(path / "features")
    if td.shape[0] != meta["frames"]:
        raise ValueError(f"{path} is corrupt: {td.shape[0]} frames, meta says {meta['frames']}")
    return [td[f"f{i}"] for i in range(meta["levels"])]
