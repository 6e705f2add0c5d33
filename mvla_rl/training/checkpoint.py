"""Training checkpoints: model, optimiser, step and RNG state, written atomically.

``resume`` continues exactly: the RNG states of torch and numpy are restored with the
weights, so a resumed run draws the same batches as an uninterrupted one.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mvla_rl.data.atomic import remove_stale, tmp_path


def save_checkpoint(path: str | Path, **state: Any) -> Path:
    """``save_checkpoint(path, model=..., optimizer=..., step=...)``: modules and optimisers
    are stored by ``state_dict()``, anything else as is."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {k: (v.state_dict() if hasattr(v, "state_dict") else v) for k, v in state.items()}
    data["rng"] = {"torch": torch.get_rng_state(), "numpy": np.random.get_state()}
    remove_stale(path)  # what killed writers left behind
    tmp = tmp_path(path)
    torch.save(data, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(
    path: str | Path,
    recipe: dict[str, Any] | None = None,
    defaults: dict[str, Any] | None = None,
    **targets: Any,
) -> dict[str, Any]:
    """Load into ``targets`` (modules / optimisers by name) and restore the RNG; returns the
    other stored values. A truncated or foreign file is a clear error, and so is one saved
    with another ``recipe`` (the settings a resumed run must share; see ``check_recipe``;
    ``defaults`` fill the settings the stored recipe predates)."""
    try:
        data = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises several types for a damaged file
        raise ValueError(f"checkpoint {path} is corrupt: {e}") from e
    if recipe is not None:
        check_recipe(path, with_defaults(data.get("recipe", recipe), defaults), recipe)
    missing = [k for k in targets if k not in data]
    if missing:
        raise ValueError(f"checkpoint {path} has no {missing}")
    for name, target in targets.items():
        target.load_state_dict(data.pop(name))
    rng = data.pop("rng")
    torch.set_rng_state(rng["torch"])
    np.random.set_state(rng["numpy"])
    return data


def with_defaults(stored: Any, defaults: dict[str, Any] | None) -> Any:
    """A stored recipe with the settings it lacks at their ``defaults``: a setting added to a
    recipe after a checkpoint was written does not make it another run's where the new run
    keeps that setting's default (which is what the old code did). Top-level keys only."""
    if not isinstance(stored, dict) or not defaults:
        return stored
    return {**{k: v for k, v in defaults.items() if k not in stored}, **stored}


def check_recipe(path: str | Path, stored: dict[str, Any], recipe: dict[str, Any]) -> None:
    """Refuse to resume a checkpoint trained with other settings (naming them)."""
    if stored != recipe:
        changed = sorted(k for k in recipe if stored.get(k) != recipe[k])
        if "datasets_content" in changed and "datasets" not in changed:
            raise ValueError(
                f"{path} was trained on other data: the datasets at the same paths have changed "
                "since (their content hashes differ), so resuming would mix two datasets in one run; "
                "start a fresh run with resume=false or another out_dir"
            )
        raise ValueError(
            f"{path} was trained with other settings ({', '.join(changed)}): resuming would "
            "mix two runs; use another out_dir, or resume=false to start over"
        )


LOGGERS = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb"}  # kind: the module it needs


def make_logger(kind: str, out: Path, name: str, start: int = 0):
    """A TorchRL logger (``torchrl.record.loggers.get_logger``) writing under ``out``:
    ``csv``, ``tensorboard`` (``pip install "mvla_rl[tb]"``) or ``wandb`` (``pip install
    "mvla_rl[wandb]"``; offline unless ``WANDB_MODE`` says otherwise).

    ``start`` is the step the run (re)starts at: what an earlier run logged from that step
    on is dropped, so a resumed run's curves continue the checkpoint's instead of
    repeating the steps after it, and a run started over (``start`` 0) in the same
    ``out`` does not append to the old run's."""
    import importlib.util

    from torchrl.record.loggers import TensorboardLogger, get_logger

    if kind not in LOGGERS:
        raise ValueError(f"unknown logger {kind!r}: use one of {sorted(LOGGERS)}")
    needs = LOGGERS[kind]
    if needs is not None and importlib.util.find_spec(needs) is None:
        extra = "tb" if kind == "tensorboard" else kind
        raise ModuleNotFoundError(
            f'logger={kind} needs the {needs!r} package: pip install "mvla_rl[{extra}]" (or logger=csv)'
        )
    if kind == "csv":
        for path in (Path(out) / name / "scalars").glob("*.csv"):
            rows = [r for r in path.read_text().splitlines() if r and int(float(r.split(",")[0])) < start]
            tmp = tmp_path(path)
            tmp.write_text("".join(f"{r}\n" for r in rows))
            os.replace(tmp, path)
    if kind == "tensorboard":  # TorchRL's, with the steps from ``start`` on purged

        class _Resumed(TensorboardLogger):
            def _create_experiment(self):
                from torch.utils.tensorboard import SummaryWriter

                return SummaryWriter(log_dir=os.path.join(self.log_dir, self.exp_name), purge_step=start)

        return _Resumed(exp_name=name, log_dir=str(out))
    wandb = {"wandb_kwargs": {"mode": os.environ.get("WANDB_MODE", "offline"), "dir": str(out)}}
    return get_logger(kind, logger_name=str(out), experiment_name=name, **wandb)
