"""Crash-safe writes: build beside the target, then rename into place; memory-mapped
directories carry a manifest of their files (size and BLAKE2b digest, computed at write)
so that a damaged or truncated file is found on open, before anything reads it."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase

TMP_MARK = ".tmp-"
MANIFEST = "manifest.json"


class DamagedDataError(ValueError):
    """A file of a dataset (or of a cache) is missing, truncated or altered."""


def file_digest(path: Path) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def directory_manifest(directory: Path) -> dict[str, dict]:
    """``{relative path: {"size", "blake2b"}}`` of every file under ``directory``."""
    directory = Path(directory)
    files = sorted(p for p in directory.rglob("*") if p.is_file() and p.name != MANIFEST)
    return {
        str(p.relative_to(directory)): {"size": p.stat().st_size, "blake2b": file_digest(p)} for p in files
    }


def verify_directory(directory: Path, checksum: bool = True) -> dict[str, dict]:
    """Check every file of a memory-mapped directory against its manifest (sizes always,
    digests when ``checksum``); a ``DamagedDataError`` names the first file that differs.
    Returns the manifest."""
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.exists():
        raise DamagedDataError(f"{directory} has no {MANIFEST}: it is incomplete or predates checksums")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DamagedDataError(f"{path} is corrupt: {e}") from e
    for name, expected in manifest.items():
        file = directory / name
        if not file.exists():
            raise DamagedDataError(f"{file} is missing")
        size = file.stat().st_size
        if size != expected["size"]:
            raise DamagedDataError(f"{file} is damaged: {size} bytes, {expected['size']} when written")
        if checksum and file_digest(file) != expected["blake2b"]:
            raise DamagedDataError(f"{file} is damaged: its checksum differs from the one written")
    return manifest


def tmp_path(path: Path) -> Path:
    return path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}")


def write_json(path: Path, data: Any) -> None:
    """Write JSON so that ``path`` holds either the old or the whole new content."""
    write_text(path, json.dumps(data, indent=1, sort_keys=True))


def write_text(path: Path, text: str) -> None:
    """Write ``text`` so that ``path`` holds either the old or the whole new content."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale(path)
    tmp = tmp_path(path)
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_memmap(td: TensorDictBase, path: Path) -> None:
    """Memory-map ``td`` into the directory ``path`` with its manifest, atomically (rename
    of a full dir); what killed writers left beside it is removed first."""
    path = Path(path)
    remove_stale(path)
    tmp = tmp_path(path)
    td.memmap_(prefix=tmp)
    manifest = directory_manifest(tmp)
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True))
    if path.exists():
        shutil.rmtree(path)
    os.rename(tmp, path)


def remove_stale(path: Path) -> int:
    """Remove ``path``'s temporary siblings (``<name>.tmp-<pid>``) but those of other live
    processes (a killed writer's, and this process's own from an earlier try); returns the
    count."""
    path = Path(path)
    stale = 0
    for p in path.parent.glob(f"{path.name}{TMP_MARK}*"):
        pid = p.name.rsplit(TMP_MARK, 1)[-1].split(".")[0]
        if pid.isdigit() and int(pid) != os.getpid() and _alive(int(pid)):
            continue
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
        stale += 1
    return stale


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, another user's
        pass
    return True


def remove_partial(root: Path) -> int:
    """Delete what an interrupted run left half-written under ``root``; returns the count."""
    stale = [p for p in root.rglob(f"*{TMP_MARK}*")]
    for p in stale:
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    return len(stale)
