"""Run a recipe script in a process of its own, as a user does, for the end-to-end recipe
tests.

A script's process is forked from a server that has imported the library once
(multiprocessing's forkserver), so that a test pays the imports (torch, tensordict, torchrl:
several seconds) once per test process, not once per script. The script runs in that fresh
process as ``python <script> <args>`` would run it: its own ``__main__``, ``sys.argv``, the
repository root as working directory, the test's environment, its stdout and stderr at the
file-descriptor level (the processes it starts write there too), its exit code. Where the
test's environment differs from the server's at start (which the imports may have read),
the script runs in a plain subprocess instead."""

from __future__ import annotations

import atexit
import multiprocessing as mp
import os
import runpy
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PRELOAD = ["torch", "tensordict", "torchrl.envs", "mvla_rl.policy", "mvla_rl.training.imitation", "hydra"]
_server_env: dict[str, str] | None = None


def _import_env() -> dict[str, str]:
    """The environment as the imports may have read it (pytest's own bookkeeping aside)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}


def forkserver() -> mp.context.ForkServerContext:
    """The multiprocessing context whose processes fork from a server with ``PRELOAD``
    imported (started on first use; its environment is the one at that time)."""
    global _server_env
    ctx = mp.get_context("forkserver")
    if _server_env is None:
        ctx.set_forkserver_preload(PRELOAD)
        _server_env = _import_env()
    return ctx


def _run_script(path: str, args: list[str], env: dict[str, str], out: str, err: str) -> None:
    """The body of a script's process: ``python path *args`` in this (forked) process."""
    os.chdir(ROOT)
    os.environ.clear()
    os.environ.update(env)
    sys.stdout.flush()
    sys.stderr.flush()
    for name, fd in ((out, 1), (err, 2)):
        target = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(target, fd)
        os.close(target)
    sys.argv = [path, *args]
    sys.path.insert(0, str((ROOT / path).parent))
    try:
        runpy.run_path(path, run_name="__main__")
    finally:
        atexit._run_exitfuncs()  # a multiprocessing child leaves by os._exit: run them as exit does


def run_recipe(script: str, args: list[str], check: bool = True) -> str:
    """``python recipes/<script> <args>`` (or ``python <script>`` for a path such as
    ``tools/x.py``) from the repository root; its stdout, or a failed assertion with the
    end of its stderr. ``check=False``: the script must fail; its stderr."""
    path = script if "/" in script else f"recipes/{script}"
    ctx = forkserver()
    if _import_env() != _server_env:
        done = subprocess.run(
            [sys.executable, path, *args], cwd=ROOT, capture_output=True, text=True, timeout=600
        )
        returncode, stdout, stderr = done.returncode, done.stdout, done.stderr
    else:
        with tempfile.TemporaryDirectory() as tmp:
            out, err = f"{tmp}/stdout", f"{tmp}/stderr"
            proc = ctx.Process(target=_run_script, args=(path, list(args), dict(os.environ), out, err))
            proc.start()
            proc.join(timeout=600)
            if proc.is_alive():
                proc.kill()
                proc.join()
            returncode = proc.exitcode
            stdout, stderr = Path(out).read_text(), Path(err).read_text()
    if not check:
        assert returncode != 0, stdout[-3000:]
        return stderr
    assert returncode == 0, stderr[-3000:]
    return stdout
