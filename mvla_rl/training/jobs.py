"""Independent training jobs run side by side on one machine, the cores shared out.

On 2 CPU cores a training step does not scale to both: two 1-thread steps at once run
more steps than one 2-thread step, while 2 threads each at once are ruinous (OpenMP
threads spinning on shared cores; docs/findings.md, "Cost"). So ``run_jobs`` gives each
running job ``cores // running`` threads and re-deals them whenever the count changes: a
job left alone (the last of a table, or the only one) gets every core back at once, not at
its next start.

A worker process gets its share when it starts and again on ``SIGUSR1`` (its handler runs
``torch.set_num_threads`` in the worker's main thread, between Python bytecodes, never
inside a parallel region). The workers are created with ``SIGUSR1`` ignored, which
``exec`` keeps, so a worker still importing is not killed by a signal before it installs
the handler.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections import deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import torch

_share: Any = None  # in a worker: the shared thread count (a multiprocessing Value)


@dataclass
class Job:
    """``fn(*args, **kwargs)``; with ``after``, it starts once job ``after`` has finished,
    given that job's result as keyword ``result_as``."""

    fn: Callable[..., Any]
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)
    after: str | None = None
    result_as: str | None = None


class InlineExecutor(Executor):
    """Runs a job in this process when it is submitted (one worker): one scheduler for
    both, which submits a job only when it has a free slot."""

    def submit(self, fn: Callable, /, *args: Any, **kwargs: Any) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as e:
            future.set_exception(e)
        return future


def _take_share(*_: Any) -> None:
    torch.set_num_threads(_share.value)


def _worker_start(share: Any) -> None:
    global _share
    _share = share
    signal.signal(signal.SIGUSR1, _take_share)
    signal.siginterrupt(signal.SIGUSR1, False)  # system calls it lands in resume
    _take_share()


def run_jobs(jobs: dict[str, Job], workers: int, done: Callable[[str, Any], None]) -> None:
    """Run ``jobs``, ``workers`` at a time: with one (or one job), each in this process in
    turn; with more, each in a worker process (spawned), this process's threads dealt out
    among the running ones. Jobs start in ``jobs``' order, except that a job waiting on another
    goes next once that one has finished. ``done(name, result)`` is called in this
    process as each finishes. After a failure no new job starts; the running ones finish
    (and are ``done``), then the first error is raised."""
    cores = torch.get_num_threads()
    workers = min(workers, len(jobs))  # one job: in this process, no worker to start
    ready = deque(name for name, job in jobs.items() if job.after is None)
    kwargs = {name: dict(job.kwargs) for name, job in jobs.items()}
    running: dict[Future, str] = {}
    error: BaseException | None = None
    executor: Executor = InlineExecutor()
    if workers > 1:
        context = multiprocessing.get_context("spawn")
        share = context.Value("i", max(1, cores // workers), lock=False)
        ignored = signal.signal(signal.SIGUSR1, signal.SIG_IGN)  # inherited by the workers until they start
        others = {child.pid for child in multiprocessing.active_children()}  # the caller's: never signalled
        executor = ProcessPoolExecutor(
            workers, mp_context=context, initializer=_worker_start, initargs=(share,)
        )

    def deal(count: int) -> None:
        """Give each of ``count`` running jobs its share of the cores, and tell the workers."""
        if workers > 1 and share.value != (n := max(1, cores // max(1, count))):
            share.value = n
            for child in multiprocessing.active_children():
                if child.pid not in others:  # the pool's workers
                    os.kill(child.pid, signal.SIGUSR1)

    try:
        with executor:
            while ready or running:
                starting = []
                while ready and len(running) + len(starting) < workers and error is None:
                    starting.append(ready.popleft())
                deal(len(running) + len(starting))
                for name in starting:
                    job = jobs[name]
                    running[executor.submit(job.fn, *job.args, **kwargs[name])] = name
                if not running:
                    break
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in finished:
                    name = running.pop(future)
                    try:
                        result = future.result()
                    except Exception as e:
                        error = error or e
                        continue
                    done(name, result)
                    waiting = [n for n, job in jobs.items() if job.after == name]
                    for n in waiting:
                        kwargs[n][jobs[n].result_as] = result
                    ready.extendleft(reversed(waiting))
    finally:
        if workers > 1:
            signal.signal(signal.SIGUSR1, ignored)
    if error is not None:
        raise error
