"""mvla_rl: TorchRL-native MemoryVLA++ (policies that remember and imagine)."""

import os

# Headless MuJoCo rendering; must be set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")  # Mesa: rasterise in the calling thread

from mvla_rl.config import PolicyConfig  # noqa: E402
from mvla_rl.policy import MemoryVLAPolicy  # noqa: E402

__version__ = "0.1.0"
__all__ = ["MemoryVLAPolicy", "PolicyConfig"]
