"""One file per task family."""
