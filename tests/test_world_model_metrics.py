from __future__ import annotations

import numpy as np

from mvla_rl.imagination.metrics import flow_epe, future_clips, psnr, ssim


def _square(x: int, size: int = 32) -> np.ndarray:
    img = np.full((size, size, 3), 40, np.uint8)
    img[12:20, x : x + 8] = 220
    return img


def test_psnr_and_ssim_values():
    a = _square(4)
    assert psnr(a, a) == float("inf") and abs(ssim(a, a) - 1.0) < 1e-9
    b = a.copy()
    b[0, 0, 0] = 50  # one pixel off by 10: mse = 100 / (32 * 32 * 3)
    assert abs(psnr(a, b) - 10 * np.log10(255**2 / (100 / 3072))) < 1e-9
    assert ssim(a, _square(12)) < ssim(a, b) < 1.0


def test_flow_epe_prefers_the_right_motion_over_copying_the_frame():
    current = _square(6)
    true = np.stack([_square(8), _square(10)])  # the square moves right 2 px per step
    copied = np.stack([current, current])
    assert flow_epe(current, true, true) == 0.0
    assert flow_epe(current, true, copied) > 0.5


def test_future_clips_stay_inside_episodes():
    episode = np.array([0, 0, 0, 0, 1, 1, 1])
    step = np.array([0, 1, 2, 3, 0, 1, 2])
    cur, fut = future_clips(episode, step, horizon=2, stride=1)
    assert cur.tolist() == [0, 1, 4] and fut.tolist() == [[1, 2], [2, 3], [5, 6]]
    cur, fut = future_clips(episode, step, horizon=1, stride=3)
    assert cur.tolist() == [0] and fut.tolist() == [[3]]
