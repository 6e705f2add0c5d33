"""Training utilities shared by the recipes."""
