"""Jobs side by side: the order and the hand-over of a result to the job that waits on
it, what a failure stops, and the cores dealt out among the running jobs."""

from __future__ import annotations

import multiprocessing
import time

import pytest
import torch

from mvla_rl.training.jobs import Job, run_jobs


def threads_until_alone(seconds: float) -> list[int]:
    """The thread counts this worker had, from its start until it got both cores."""
    seen = [torch.get_num_threads()]
    end = time.monotonic() + seconds
    while seen[-1] < 2 and time.monotonic() < end:
        time.sleep(0.05)
        seen.append(torch.get_num_threads())
    return sorted(set(seen))


def threads_after(seconds: float) -> int:
    time.sleep(seconds)
    return torch.get_num_threads()


def test_a_waiting_job_goes_next_with_the_result_it_waits_on_and_a_failure_stops_new_ones():
    calls = []

    def row(name, **kwargs):
        calls.append(name)
        if name == "bad":
            raise RuntimeError("bad row")
        return {"row": name} | kwargs

    def world_model():
        calls.append("world_model")
        return 1.5

    done = {}
    jobs = {
        "wm": Job(world_model),
        "a": Job(row, ("a",), {"x": 1}),
        "pp": Job(row, ("pp",), {"x": 1}, after="wm", result_as="minutes"),
        "b": Job(row, ("b",)),
    }
    run_jobs(jobs, 1, done.__setitem__)
    assert calls == ["world_model", "pp", "a", "b"]  # pp straight after the job it waits on
    assert done == {
        "wm": 1.5,
        "pp": {"row": "pp", "x": 1, "minutes": 1.5},
        "a": {"row": "a", "x": 1},
        "b": {"row": "b"},
    }
    calls.clear()
    done.clear()
    jobs = {n: Job(row, (n,)) for n in ("a", "bad", "b")}
    with pytest.raises(RuntimeError, match="bad row"):
        run_jobs(jobs, 1, done.__setitem__)
    assert calls == ["a", "bad"] and done == {"a": {"row": "a"}}  # done as it finished; b never began


def test_running_jobs_share_the_cores_and_the_last_one_gets_them_all():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    own = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(60,))
    own.start()  # the caller's own process: the workers' signal must not reach it
    try:
        done = {}
        jobs = {"long": Job(threads_until_alone, (20.0,)), "short": Job(threads_after, (1.0,))}
        run_jobs(jobs, 2, done.__setitem__)
        assert own.is_alive()
    finally:
        own.kill()
        torch.set_num_threads(before)
    assert done["short"] == 1  # two running: one thread each
    assert done["long"] == [1, 2]  # then, alone, both cores, while it runs
