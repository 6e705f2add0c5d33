"""Running an independent branch of an inference call beside the rest of it.

At batch 1 a policy call is bound by per-operation overhead, so one of the machine's cores
idles for much of it. Two branches that do not read each other's outputs (MemoryVLA++'s
world model and the encoder + memory) can then run at once: ``beside(fn, *args)`` starts
``fn(*args)`` in a worker thread and returns a function that waits for its result. Torch's
kernels and traced graphs release the GIL while they run, so the branches overlap.

A branch runs beside only where that is exact: without gradients and outside Python
dispatch modes (``FlopCounterMode``), both of which are thread-local and would not follow
``fn`` into the worker. Elsewhere ``fn`` runs when its result is asked for.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch
from torch.utils._python_dispatch import _get_current_dispatch_mode

T = TypeVar("T")

_worker: tuple[int, ThreadPoolExecutor] | None = None


def _executor() -> ThreadPoolExecutor:
    """One worker thread per process (a forked collector worker makes its own: the
    parent's thread does not exist in the child)."""
    global _worker
    if _worker is None or _worker[0] != os.getpid():
        _worker = (os.getpid(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="mvla-beside"))
    return _worker[1]


def can_run_beside() -> bool:
    """Whether a branch started here may run in another thread: no gradients, no dispatch mode."""
    return not torch.is_grad_enabled() and _get_current_dispatch_mode() is None


def beside(fn: Callable[..., T], *args, enabled: bool = True) -> Callable[[], T]:
    """``fn(*args)`` started in the worker thread (``enabled`` and ``can_run_beside()``),
    else deferred; call the returned function for its result (exceptions re-raised there)."""
    if not (enabled and can_run_beside()):
        return lambda: fn(*args)
    inference = torch.is_inference_mode_enabled()

    def run() -> T:
        with torch.inference_mode(inference), torch.no_grad():  # grad modes are per thread
            return fn(*args)

    return _executor().submit(run).result
