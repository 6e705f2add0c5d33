"""mvla_rl: TorchRL-native MemoryVLA++ (policies that remember and imagine)."""

import os

# Headless MuJoCo rendering; must be set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
