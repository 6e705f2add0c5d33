"""Frames [T, H, W, 3] (uint8 RGB) to and from H.264 mp4 (PyAV, playable in a browser),
GIF, or a PNG strip; an evaluated episode replayed at a viewing resolution."""

from __future__ import annotations

import os
from pathlib import Path

import av
import numpy as np
from PIL import Image


def _check(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
    return frames


def write_video(frames: np.ndarray, path: str | Path, fps: int = 10) -> Path:
    """mp4 (H.264) or GIF (Pillow) by the file's suffix; written atomically."""
    frames, path = _check(frames), Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    if path.suffix == ".gif":
        images = [Image.fromarray(f) for f in frames]
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    elif path.suffix == ".mp4":
        encode_mp4(frames, tmp, fps)
    else:
        raise ValueError(f"unknown video format {path.suffix!r}: use .mp4 or .gif")
    os.replace(tmp, path)
    return path


def encode_mp4(frames: np.ndarray, path: str | Path, fps: int = 10, crf: int = 18) -> None:
    """H.264 (yuv420p, so odd sizes are padded by one pixel with the edge) at quality ``crf``
    (0 lossless .. 51; 18 is visually lossless)."""
    frames = _check(frames)
    h, w = frames.shape[1:3]
    pad = ((0, 0), (0, h % 2), (0, w % 2), (0, 0))
    frames = np.pad(frames, pad, mode="edge") if h % 2 or w % 2 else frames
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=fps, options={"crf": str(crf)})
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())


def read_video(path: str | Path) -> np.ndarray:
    """Every frame of a video file as uint8 RGB [T, H, W, 3]."""
    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    if not frames:
        raise ValueError(f"{path} holds no video frames")
    return np.stack(frames)


def frame_strip(frames: np.ndarray, count: int = 6) -> np.ndarray:
    """``count`` frames evenly spread over the episode, side by side [H, count * W, 3]."""
    frames = _check(frames)
    idx = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    return np.concatenate(list(frames[idx]), axis=1)


def write_png(image: np.ndarray, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path)
    return path


def replay_frames(task: str, seed: int, actions: np.ndarray, image_size: int) -> np.ndarray:
    """The frames [T, S, S, 3] a policy saw in an episode of suite task ``task`` (layout
    ``seed``) that took ``actions`` [T, ..., 7] (a macro action's steps in order), rendered
    again at ``image_size``: the simulation is deterministic, so the replay is the episode
    (equal, pixel for pixel, at the policy's own size), at a size a person can watch."""
    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import step_mdp

    import envs

    env = envs.make(task, image_size=image_size)
    td = env.reset(TensorDict({envs.SEED_KEY: torch.tensor(seed)}, []))
    frames = []
    try:
        for action in np.asarray(actions, dtype=np.float32):
            frames.append(td["observation", "image"].permute(1, 2, 0).numpy())
            for step in action.reshape(-1, action.shape[-1]):
                td = env.step(td.set("action", torch.from_numpy(step)))
                done = bool(td["next", "done"])
                td = step_mdp(td)
                if done:
                    break
    finally:
        env.close()
    return np.stack(frames)
