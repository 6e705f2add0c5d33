import inspect
import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

if "PYTEST_XDIST_WORKER" in os.environ:
    # one of several test processes (pytest -n N): one thread each, and for the processes it
    # starts, so that processes x threads stay within the cores (more run many times slower)
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)

# what makes a test slow: it runs a recipe in a subprocess, or starts worker processes
SLOW_CALLS = ("run_recipe(", "mp.spawn(", "ParallelEnv(", "MultiSyncCollector(", "num_envs=2,", "workers=2")


def pytest_collection_modifyitems(items):
    """Mark ``slow`` (deselect with ``-m "not slow"``) every test whose body starts
    processes; the rest is the fast tier of unit tests."""
    for item in items:
        fn = getattr(item, "function", None)
        try:
            source = inspect.getsource(fn) if fn is not None else ""
        except (OSError, TypeError):
            source = ""
        if any(call in source for call in SLOW_CALLS):
            item.add_marker(pytest.mark.slow)
