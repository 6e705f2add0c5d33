"""The recipes' optimiser: AdamW with PyTorch's fused kernel wherever it applies.

PyTorch's default AdamW on CPU updates the parameters one tensor at a time in Python; the
fused kernel does all of them in one call. On the default policies' 196-256 tensors that
is 14-29 ms against 3-6 ms an update on 2 CPU cores, 3-6% of a CPU benchmark training step
(``recipes/bench_train_step.py``'s ``optimizer``). The update is the same up to float
rounding.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch
from torch.distributed.tensor import DTensor

FUSED_DEVICES = ("cpu", "cuda")


def fusable(params: list[torch.Tensor]) -> bool:
    """Whether the fused kernel takes ``params``: floating point, plain tensors (not
    FSDP's DTensor shards), all on one CPU or CUDA device type."""
    kinds = {p.device.type for p in params}
    return (
        bool(params)
        and len(kinds) == 1
        and kinds <= set(FUSED_DEVICES)
        and all(p.is_floating_point() and not isinstance(p, DTensor) for p in params)
    )


def adamw(params: Iterable[torch.Tensor] | Iterable[dict[str, Any]], **kwargs: Any) -> torch.optim.AdamW:
    """``torch.optim.AdamW(params, **kwargs)``, fused where ``fusable``; ``params`` is a
    list of tensors or of parameter groups (dicts with ``"params"``)."""
    groups = [g | {"params": list(g["params"])} if isinstance(g, dict) else g for g in params]
    tensors = [p for g in groups for p in (g["params"] if isinstance(g, dict) else [g])]
    return torch.optim.AdamW(groups, fused=fusable(tensors) or None, **kwargs)
