"""Maintenance tools of the repository (not part of the library)."""
