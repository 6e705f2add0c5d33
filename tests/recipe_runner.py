"""Run a recipe script in a subprocess, as a user does, for the end-to-end recipe tests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_recipe(script: str, args: list[str], check: bool = True) -> str:
    """``python recipes/<script> <args>`` (or ``python <script>`` for a path such as
    ``tools/x.py``) from the repository root; its stdout, or a failed assertion with the
    end of its stderr. ``check=False``: the script must fail; its stderr."""
    path = script if "/" in script else f"recipes/{script}"
    out = subprocess.run(
        [sys.executable, path, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    if not check:
        assert out.returncode != 0, out.stdout[-3000:]
        return out.stderr
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout
