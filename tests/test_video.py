from __future__ import annotations

import av
import numpy as np
import pytest
from PIL import Image

from mvla_rl.evaluation.video import frame_strip, read_video, write_video


def _frames(t=5):
    frames = np.zeros((t, 16, 24, 3), np.uint8)
    for i in range(t):
        frames[i, :, : 4 * (i + 1)] = (255, 0, 0)
    return frames


def test_mp4_and_gif_round_trip(tmp_path):
    frames = _frames()
    mp4 = write_video(frames, tmp_path / "v.mp4")
    with av.open(str(mp4)) as container:
        assert container.streams.video[0].codec_context.name == "h264"  # plays in a browser
    back = read_video(mp4)
    assert back.shape == (5, 16, 24, 3)
    assert np.abs(back.astype(int) - frames).mean() < 3  # within the codec's tolerance
    odd = read_video(write_video(frames[:, :15, :23], tmp_path / "odd.mp4"))  # yuv420p pads to even
    assert odd.shape == (5, 16, 24, 3)
    gif = Image.open(write_video(frames, tmp_path / "v.gif"))
    assert gif.n_frames == 5
    gif.seek(4)
    assert np.asarray(gif.convert("RGB"))[0, 19, 0] > 200  # the last frame's red bar reaches x=19
    assert not list(tmp_path.glob(".*tmp*"))


def test_strip_and_bad_frames():
    strip = frame_strip(_frames(), count=3)
    assert strip.shape == (16, 72, 3)
    np.testing.assert_array_equal(strip[:, :24], _frames()[0])
    with pytest.raises(ValueError, match="uint8"):
        write_video(np.zeros((2, 8, 8, 3), np.float32), "x.mp4")
    with pytest.raises(ValueError, match="unknown video format"):
        write_video(_frames(), "x.avi")
