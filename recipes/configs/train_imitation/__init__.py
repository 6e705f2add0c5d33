"""The imitation recipe's config and its presets (preset=gpu)."""
