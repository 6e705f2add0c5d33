"""mvla_rl: TorchRL-native MemoryVLA++ (policies that remember and imagine)."""

import os

# Headless MuJoCo rendering; must be set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")  # Mesa: rasterise in the calling thread

__version__ = "0.1.0"
