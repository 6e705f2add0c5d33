"""Frames [T, H, W, 3] (uint8 RGB) to and from H.264 mp4 (PyAV, playable in a browser),
GIF, or a PNG strip."""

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
