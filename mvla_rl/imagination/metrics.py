"""Video prediction metrics: PSNR, SSIM and optical-flow end-point error.

All take uint8 RGB frames [..., H, W, 3] (numpy) of the true and imagined future. The
flow EPE compares OpenCV Farneback flow from the current frame to each true future
frame with the flow to the imagined one: it measures whether the predicted *motion* is
right, which PSNR barely sees for small moving objects.
"""

from __future__ import annotations

import cv2
import numpy as np


def mse(true: np.ndarray, pred: np.ndarray) -> float:
    return float(np.mean((true.astype(np.float64) - pred.astype(np.float64)) ** 2))


def psnr(true: np.ndarray, pred: np.ndarray) -> float:
    """PSNR in dB (inf for identical frames: average MSEs, then convert, over a dataset)."""
    return psnr_of_mse(mse(true, pred))


def psnr_of_mse(value: float) -> float:
    return float("inf") if value == 0 else float(10 * np.log10(255.0**2 / value))


def _blur(z: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(z, (11, 11), 1.5)


def ssim(true: np.ndarray, pred: np.ndarray) -> float:
    """Mean SSIM (Gaussian window 11, sigma 1.5) over frames and channels."""
    a = true.astype(np.float64).reshape(-1, *true.shape[-3:])
    b = pred.astype(np.float64).reshape(-1, *pred.shape[-3:])
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    scores = []
    for x, y in zip(a, b, strict=True):
        mx, my = _blur(x), _blur(y)
        vx, vy, cxy = _blur(x * x) - mx**2, _blur(y * y) - my**2, _blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
        scores.append(s.mean())
    return float(np.mean(scores))


def _flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ga, gb = (cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY) for f in (a, b))
    return cv2.calcOpticalFlowFarneback(ga, gb, None, 0.5, 3, 9, 3, 5, 1.1, 0)


def flow_epe(current: np.ndarray, true: np.ndarray, pred: np.ndarray) -> float:
    """Mean end-point error (pixels) between flow(current -> true_k) and flow(current -> pred_k).

    current [H, W, 3]; true, pred [K, H, W, 3].
    """
    errors = [
        np.linalg.norm(_flow(current, t) - _flow(current, p), axis=-1).mean()
        for t, p in zip(true, pred, strict=True)
    ]
    return float(np.mean(errors))


def future_clips(
    episode: np.ndarray, step: np.ndarray, horizon: int, stride: int
) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices of (current, next ``horizon`` frames every ``stride`` steps) within episodes.

    episode, step: per-frame episode id and step index [N] of a dataset stored in time
    order. Returns current [M] and future [M, horizon] for every frame whose whole future
    lies in its own episode.
    """
    offsets = stride * np.arange(1, horizon + 1)
    idx = np.arange(len(episode))
    future = idx[:, None] + offsets[None]
    inside = future[:, -1] < len(episode)
    future, idx = future[inside], idx[inside]
    same = (episode[future] == episode[idx, None]).all(1) & (step[future] == step[idx, None] + offsets).all(1)
    return idx[same], future[same]
