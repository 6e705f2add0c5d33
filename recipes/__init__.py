"""The recipes: hydra scripts (``python recipes/<name>.py key=value ...``), also installed as
the ``mvla-*`` commands (``[project.scripts]`` in pyproject.toml)."""
