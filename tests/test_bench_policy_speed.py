"""The latency benchmark's FLOPs count: a call's mean over one imagination refresh cycle."""

from __future__ import annotations

import json

from tests.recipe_runner import run_recipe


def test_flops_only_bench_counts_a_refresh_cycles_mean_call(tmp_path):
    out = tmp_path / "flops.json"
    run_recipe("bench_policy_speed.py", ["timed=false", "batches=[1]", "image_size=32", f"out={out}"])
    row = json.loads(out.read_text())["batch1"]
    assert "latency_ms" not in row  # nothing timed
    f = row["megaflops"]
    assert f["memoryvla_step1000"] == f["memoryvla_step16"]  # the bank is bounded: the same shapes
    assert f["memoryvla_step16"] > f["reactive"]
    world_model = f["memoryvla_pp"] - f["memoryvla_step16"]  # refresh 1: the world model every call
    assert world_model > f["world_model"] > 0
    # refresh 4: the world model once in four calls (and a frame encoded in the call before)
    extra = f["memoryvla_pp_refresh4"] - f["memoryvla_step16"]
    assert world_model / 4 < extra < world_model / 2
    assert row["pp_refresh4_over_memoryvla_flops"] == f["memoryvla_pp_refresh4"] / f["memoryvla_step16"]
