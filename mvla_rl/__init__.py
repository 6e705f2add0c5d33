"""mvla_rl: TorchRL-native MemoryVLA++ (policies that remember and imagine)."""

__version__ = "0.1.0"
