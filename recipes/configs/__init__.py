"""Hydra configs of the recipes (a package, so that the installed ``mvla-*`` commands find them)."""
