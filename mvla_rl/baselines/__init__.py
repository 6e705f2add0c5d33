"""Baselines outside the VLA family: the stable-baselines3 PPO reference from pixels."""
