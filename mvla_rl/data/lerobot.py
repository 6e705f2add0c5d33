"""LeRobot datasets in and out: a local LeRobot v2.1 / v3.0 dataset (parquet + mp4 + meta)
imported into the project's demo format, and a demo dataset exported to LeRobot's.

The layouts are LeRobot's documented ones (nothing is downloaded):

- v2.1: ``meta/info.json``, ``meta/tasks.jsonl``, ``meta/episodes.jsonl``,
  ``data/chunk-XXX/episode_XXXXXX.parquet`` (one episode a file),
  ``videos/chunk-XXX/<video key>/episode_XXXXXX.mp4``.
- v3.0: ``meta/info.json``, ``meta/tasks.parquet``, ``meta/episodes/chunk-XXX/file-XXX.parquet``
  (per episode: its row range ``dataset_from_index`` .. ``dataset_to_index`` and, per video
  key, the file and ``from_timestamp`` of its frames), ``data/chunk-XXX/file-XXX.parquet``
  and ``videos/<video key>/chunk-XXX/file-XXX.mp4`` holding many episodes each.

Columns: ``observation.images.<camera>`` (video), ``observation.state``, ``action``,
``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``, ``next.reward``,
``next.done``. The task string of a frame becomes its ``language_instruction``. Frames go
through H.264 (``crf`` 18 by default), so they come back within the codec's tolerance;
actions, states and instructions come back exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tensordict import NonTensorStack, TensorDict

from mvla_rl.data.atomic import write_json, write_memmap
from mvla_rl.data.demos import FORMAT, DemoDataset, write_card
from mvla_rl.evaluation.video import encode_mp4, read_video

VERSIONS = ("v2.1", "v3.0")
IMAGE = "observation.images.image"
CHUNK = "chunk-000"


def _check_version(version: str) -> str:
    if version not in VERSIONS:
        raise ValueError(f"unknown LeRobot codebase_version {version!r}: use one of {VERSIONS}")
    return version


# ---- export -------------------------------------------------------------------------
def export_lerobot(dataset: str | Path, out: str | Path, version: str = "v3.0", fps: int = 10) -> Path:
    """Write the demo dataset ``dataset`` as a LeRobot dataset of ``version`` in ``out``."""
    _check_version(version)
    ds = DemoDataset(dataset)
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty: export into a new directory")
    f = ds.frames
    image = f["observation", "image"].permute(0, 2, 3, 1).numpy()  # [N, H, W, 3]
    state = f.get(("observation", "state"), None)
    texts = f["language_instruction"].tolist()
    tasks = list(dict.fromkeys(texts))
    episode = f["episode"].numpy()
    columns = {
        "action": f["action"].float().numpy(),
        "timestamp": f["step"].numpy().astype(np.float32) / fps,
        "frame_index": f["step"].numpy().astype(np.int64),
        "episode_index": episode.astype(np.int64),
        "index": np.arange(len(episode), dtype=np.int64),
        "task_index": np.array([tasks.index(t) for t in texts], dtype=np.int64),
        "next.reward": f["reward"].reshape(-1).float().numpy(),
        "next.done": f["done"].reshape(-1).numpy(),
    }
    if state is not None:
        columns["observation.state"] = state.float().numpy()
    features = {k: _feature(v) for k, v in columns.items()}
    features[IMAGE] = {
        "dtype": "video",
        "shape": list(image.shape[1:]),
        "names": ["height", "width", "channels"],
        "info": {"video.codec": "h264", "video.pix_fmt": "yuv420p", "video.fps": fps},
    }
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    bounds = list(zip(starts.tolist(), np.r_[starts[1:], len(episode)].tolist(), strict=True))
    (out / "meta").mkdir(parents=True, exist_ok=True)
    if version == "v2.1":
        for e, (lo, hi) in enumerate(bounds):
            _write_table(
                {k: v[lo:hi] for k, v in columns.items()}, out / f"data/{CHUNK}/episode_{e:06d}.parquet"
            )
            _video(image[lo:hi], out / f"videos/{CHUNK}/{IMAGE}/episode_{e:06d}.mp4", fps)
        _write_jsonl(out / "meta/tasks.jsonl", [{"task_index": i, "task": t} for i, t in enumerate(tasks)])
        _write_jsonl(
            out / "meta/episodes.jsonl",
            [
                {"episode_index": e, "tasks": [texts[lo]], "length": hi - lo}
                for e, (lo, hi) in enumerate(bounds)
            ],
        )
        paths = {
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        }
    else:
        _write_table(columns, out / f"data/{CHUNK}/file-000.parquet")
        _video(image, out / f"videos/{IMAGE}/{CHUNK}/file-000.mp4", fps)
        pq.write_table(
            pa.table({"task_index": list(range(len(tasks))), "task": tasks}),
            out / "meta/tasks.parquet",
        )
        meta = {
            "episode_index": list(range(len(bounds))),
            "tasks": [[texts[lo]] for lo, _ in bounds],
            "length": [hi - lo for lo, hi in bounds],
            "data/chunk_index": [0] * len(bounds),
            "data/file_index": [0] * len(bounds),
            "dataset_from_index": [lo for lo, _ in bounds],
            "dataset_to_index": [hi for _, hi in bounds],
            f"videos/{IMAGE}/chunk_index": [0] * len(bounds),
            f"videos/{IMAGE}/file_index": [0] * len(bounds),
            f"videos/{IMAGE}/from_timestamp": [lo / fps for lo, _ in bounds],
            f"videos/{IMAGE}/to_timestamp": [hi / fps for _, hi in bounds],
        }
        (out / f"meta/episodes/{CHUNK}").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(meta), out / f"meta/episodes/{CHUNK}/file-000.parquet")
        paths = {
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        }
    info = {
        "codebase_version": version,
        "robot_type": "mvla_gripper",
        "total_episodes": len(bounds),
        "total_frames": len(episode),
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(bounds)}"},
        **paths,
        "features": features,
    }
    write_json(out / "meta/info.json", info)
    return out


def _feature(values: np.ndarray) -> dict:
    shape = list(values.shape[1:]) or [1]
    return {"dtype": str(values.dtype), "shape": shape, "names": None}


def _write_table(columns: dict[str, np.ndarray], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: (list(v) if v.ndim > 1 else v) for k, v in columns.items()}
    pq.write_table(pa.table(arrays), path)


def _write_jsonl(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _video(frames: np.ndarray, path: Path, fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    encode_mp4(frames, path, fps)


# ---- import -------------------------------------------------------------------------
def import_lerobot(
    source: str | Path, out: str | Path, task: str | None = None, camera: str = "image"
) -> Path:
    """Convert the local LeRobot dataset ``source`` (v2.1 or v3.0) into a demo dataset in
    ``out`` that ``train_imitation`` reads. ``camera``: which ``observation.images.<camera>``
    becomes ``("observation", "image")`` (frames must be square); ``task``: the dataset's
    task name in the card (default: the source directory's name)."""
    source, out = Path(source), Path(out)
    info_path = source / "meta/info.json"
    if not info_path.exists():
        raise FileNotFoundError(f"{source} is not a LeRobot dataset: meta/info.json is missing")
    info = json.loads(info_path.read_text())
    version = _check_version(info.get("codebase_version", "?"))
    key = f"observation.images.{camera}"
    if info.get("features", {}).get(key, {}).get("dtype") != "video":
        videos = [k for k, v in info.get("features", {}).items() if v.get("dtype") == "video"]
        raise KeyError(f"{source} has no video feature {key!r} (its videos: {videos}); pass camera=")
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty: import into a new directory")
    fps = float(info["fps"])
    tasks = _tasks(source, version)
    episodes = _episodes(source, version)
    parts = []
    for e, meta in enumerate(episodes):
        rows = _episode_rows(source, info, version, meta)
        frames = _episode_frames(source, info, version, meta, key, fps, len(rows["action"]))
        n = len(rows["action"])
        if frames.shape[1] != frames.shape[2]:
            raise ValueError(
                f"{source}: {key} frames are {frames.shape[1]}x{frames.shape[2]}; "
                "the policy reads square ones"
            )
        steps = torch.arange(n)
        done = torch.as_tensor(rows.get("next.done", np.r_[np.zeros(n - 1, bool), True])).bool().view(n, 1)
        obs = {"image": torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()}
        if "observation.state" in rows:
            obs["state"] = torch.as_tensor(np.stack(rows["observation.state"]), dtype=torch.float32)
        td = TensorDict(
            {
                "observation": obs,
                "action": torch.as_tensor(np.stack(rows["action"]), dtype=torch.float32),
                "reward": torch.as_tensor(rows.get("next.reward", np.zeros(n)), dtype=torch.float32).view(
                    n, 1
                ),
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
                "success": torch.zeros(n, 1, dtype=torch.bool),
                "score": torch.zeros(n, 1),
                "episode": torch.full((n,), e, dtype=torch.int64),
                "step": steps,
                "task_id": torch.zeros(n, dtype=torch.int64),
                "is_init": (steps == 0).view(n, 1),
            },
            batch_size=[n],
        )
        td.set("language_instruction", NonTensorStack.from_list([tasks[int(i)] for i in rows["task_index"]]))
        parts.append(td)
    _DECODED.clear()  # the last v3 video file's frames: not kept past the import
    frames = torch.cat(parts)
    name = task or source.name
    write_memmap(frames, out / "frames")
    card = {
        "format": FORMAT,
        "tasks": [name],
        "source": {"lerobot": str(source), "codebase_version": version, "fps": fps},
        "image_size": int(frames["observation", "image"].shape[-1]),
        "frames": int(frames.shape[0]),
        "num_episodes": len(parts),
        "episodes": [
            {
                "task": name,
                "index": i,
                "seed": None,
                "length": int(p.shape[0]),
                "success": False,
                "score": 0.0,
            }
            for i, p in enumerate(parts)
        ],
        "keys": sorted("/".join(k) if isinstance(k, tuple) else k for k in frames.keys(True, True)),
    }
    write_card(out, card)
    return out


def _tasks(source: Path, version: str) -> dict[int, str]:
    if version == "v2.1":
        rows = [json.loads(line) for line in (source / "meta/tasks.jsonl").read_text().splitlines() if line]
        return {int(r["task_index"]): r["task"] for r in rows}
    table = pq.read_table(source / "meta/tasks.parquet").to_pydict()
    names = table.get("task") or table.get("__index_level_0__")  # a column, or pandas' index
    return {int(i): t for i, t in zip(table["task_index"], names, strict=True)}


def _episodes(source: Path, version: str) -> list[dict]:
    if version == "v2.1":
        lines = (source / "meta/episodes.jsonl").read_text().splitlines()
        return sorted((json.loads(x) for x in lines if x), key=lambda r: r["episode_index"])
    files = sorted((source / "meta/episodes").rglob("*.parquet"))
    rows = [r for p in files for r in pq.read_table(p).to_pylist()]
    return sorted(rows, key=lambda r: r["episode_index"])


def _episode_rows(source: Path, info: dict, version: str, meta: dict) -> dict[str, list]:
    e = int(meta["episode_index"])
    if version == "v2.1":
        chunk = e // int(info.get("chunks_size", 1000))
        path = source / info["data_path"].format(episode_chunk=chunk, episode_index=e)
        return pq.read_table(path).to_pydict()
    path = source / info["data_path"].format(
        chunk_index=meta["data/chunk_index"], file_index=meta["data/file_index"]
    )
    table = pq.read_table(path)
    lo = int(meta["dataset_from_index"]) - int(table["index"][0].as_py())
    return table.slice(lo, int(meta["dataset_to_index"]) - int(meta["dataset_from_index"])).to_pydict()


_DECODED: dict[Path, np.ndarray] = {}


def _episode_frames(
    source: Path, info: dict, version: str, meta: dict, key: str, fps: float, n: int
) -> np.ndarray:
    e = int(meta["episode_index"])
    if version == "v2.1":
        chunk = e // int(info.get("chunks_size", 1000))
        path = source / info["video_path"].format(episode_chunk=chunk, video_key=key, episode_index=e)
        frames = read_video(path)
        start = 0
    else:
        path = source / info["video_path"].format(
            video_key=key,
            chunk_index=meta[f"videos/{key}/chunk_index"],
            file_index=meta[f"videos/{key}/file_index"],
        )
        if path not in _DECODED:  # a v3 video file holds many episodes: decode it once
            _DECODED.clear()
            _DECODED[path] = read_video(path)
        frames = _DECODED[path]
        start = int(round(float(meta[f"videos/{key}/from_timestamp"]) * fps))
    if start + n > len(frames):
        raise ValueError(f"{path} holds {len(frames) - start} frames of episode {e}, its data {n}")
    return frames[start : start + n]
