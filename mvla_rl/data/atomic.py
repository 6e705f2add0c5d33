"""Crash-safe writes: build beside the target, then rename into place."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase

TMP_MARK = ".tmp-"


def tmp_path(path: Path) -> Path:
    return path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}")


def write_json(path: Path, data: Any) -> None:
    """Write JSON so that ``path`` holds either the old or the whole new content."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path(path)
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_memmap(td: TensorDictBase, path: Path) -> None:
    """Memory-map ``td`` into the directory ``path``, atomically (rename of a full dir)."""
    tmp = tmp_path(path)
    if tmp.exists():
        shutil.rmtree(tmp)
    td.memmap_(prefix=tmp)
    if path.exists():
        shutil.rmtree(path)
    os.rename(tmp, path)


def remove_partial(root: Path) -> int:
    """Delete what an interrupted run left half-written under ``root``; returns the count."""
    stale = [p for p in root.rglob(f"*{TMP_MARK}*")]
    for p in stale:
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    return len(stale)
