"""Rollouts, metrics and media."""
