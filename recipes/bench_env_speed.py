"""How fast the task suite steps with pixels, beside the bare MuJoCo loop.

    python recipes/bench_env_speed.py

For each task: (1) the bare loop, ``mj_step`` + render of the same scene driven by
the same random actions, with no task logic (the limit on this machine); (2) the TorchRL env
with one scene; (3) one process stepping ``batch`` scenes; (4) ``ParallelEnv`` with
``workers`` processes of ``batch`` scenes each. Measurements alternate and the best
of ``repeats`` is kept. Then demo-collection frames per second. For each dm-control
task: ``make_dmc`` beside the suite env under TorchRL's wrapper as it comes (the suite's
shadow map and multisampling, TorchRL's ``frame_skip``, which renders every skipped
control step), and macro actions with and without rendering only their last frame.
Prints a table and writes JSON.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig

import envs
from envs.scene import SUBSTEPS, build_model
from mvla_rl.data import DemoConfig, collect_demos
from mvla_rl.data.atomic import write_json


def bare_loop(task: str, image_size: int, steps: int) -> float:
    """mj_step + render of the task's scene, driven through the same controller by
    random actions, with no task logic, observation building or TorchRL."""
    import mujoco  # after `envs`, which selects headless rendering (MUJOCO_GL=egl)

    from envs.robot import GripperController

    model = build_model(envs.task_class(task).objects_xml())
    data = mujoco.MjData(model)
    controller = GripperController(model)
    controller.reset(data, np.array(envs.task_class(task).home), 0.08)
    renderer = mujoco.Renderer(model, image_size, image_size)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 7))
    start = time.perf_counter()
    for t in range(steps):
        controller.apply(data, actions[t])
        mujoco.mj_step(model, data, nstep=SUBSTEPS)
        renderer.update_scene(data, camera="front")
        renderer.render()
    elapsed = time.perf_counter() - start
    renderer.close()
    return steps / elapsed


def torchrl_rate(env, steps: int, scenes: int) -> float:
    """``env.rollout`` with random actions: stepping plus stacking the trajectory."""
    env.set_seed(0)
    env.rollout(5, break_when_any_done=False)  # warm up (worker start, first render)
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return steps * scenes / (time.perf_counter() - start)


def step_loop_rate(env, steps: int, scenes: int, macro: int = 1) -> float:
    """A ``step_and_maybe_reset`` loop with random actions, as a collector steps an env
    (without ``rollout``'s stacking of the whole trajectory at the end); ``macro > 1``:
    each step is a macro action of that many actions (an env with a ``MultiAction``),
    counted as that many env steps."""
    env.set_seed(0)
    td = env.reset()
    if macro > 1:
        actions = env.base_env.action_spec.rand(torch.Size([steps, macro]))
    else:
        actions = env.action_spec.rand(torch.Size([steps]))
    start = time.perf_counter()
    for t in range(steps):
        td.set("action", actions[t])
        _, td = env.step_and_maybe_reset(td)
    return steps * scenes * macro / (time.perf_counter() - start)


def dmc_rates(
    task: str, image_size: int, steps: int, repeats: int, frame_skip: int = 2, macro: int = 8
) -> dict:
    """Steps/s of ``make_dmc`` and of the same suite task under TorchRL's dm-control
    wrapper with its defaults; then of macro actions of ``macro`` steps through
    ``MacroAction`` (only the last frame rendered) and through TorchRL's ``MultiAction``
    (every frame rendered). Measured alternately, best of ``repeats``."""
    from dm_control import suite
    from torchrl.envs import DMControlWrapper, MultiAction, TransformedEnv

    from envs.dmc import DMC_TASKS, make_dmc
    from mvla_rl.action import MacroAction

    domain, name = DMC_TASKS[task][:2]

    def dmc():
        return make_dmc(task, image_size=image_size, max_steps=10**6, frame_skip=frame_skip)

    default = DMControlWrapper(
        suite.load(domain, name),
        from_pixels=True,
        pixels_only=False,
        frame_skip=frame_skip,
        render_kwargs={"width": image_size, "height": image_size},
    )
    fast = dmc()
    skipping = TransformedEnv(dmc(), MacroAction())
    rendering = TransformedEnv(dmc(), MultiAction(reward_aggregation="sum"))
    best = dict.fromkeys(("make_dmc", "torchrl_default", "macro_skip_render", "macro_render_all"), 0.0)
    for _ in range(repeats):
        best["make_dmc"] = max(best["make_dmc"], step_loop_rate(fast, steps, 1))
        best["torchrl_default"] = max(best["torchrl_default"], step_loop_rate(default, steps, 1))
        calls = steps // macro
        best["macro_skip_render"] = max(best["macro_skip_render"], step_loop_rate(skipping, calls, 1, macro))
        best["macro_render_all"] = max(best["macro_render_all"], step_loop_rate(rendering, calls, 1, macro))
    best["speedup"] = best["make_dmc"] / best["torchrl_default"]
    best["macro_speedup"] = best["macro_skip_render"] / best["macro_render_all"]
    return best


def collection_rate(task: str, episodes: int, workers: int, image_size: int) -> float:
    out = Path(tempfile.mkdtemp())
    try:
        start = time.perf_counter()
        cfg = DemoConfig(
            tasks=[task], episodes=episodes, workers=workers, image_size=image_size, out_dir=str(out)
        )
        collect_demos(cfg, progress=False)
        frames = json.loads((out / "card.json").read_text())["frames"]
        return frames / (time.perf_counter() - start)
    finally:
        shutil.rmtree(out, ignore_errors=True)


@hydra.main(config_path="configs", config_name="bench_env_speed", version_base="1.3")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    results = {"image_size": cfg.image_size, "batch": cfg.batch, "workers": cfg.workers, "tasks": {}}
    for task in cfg.tasks:
        single = envs.make(task, image_size=cfg.image_size)
        batched = envs.make(task, num_envs=cfg.batch, num_workers=0, image_size=cfg.image_size)
        parallel = envs.make(
            task, num_envs=cfg.batch * cfg.workers, num_workers=cfg.workers, image_size=cfg.image_size
        )
        best = {"bare": 0.0, "single": 0.0, "batched": 0.0, "batched_loop": 0.0, "parallel": 0.0}
        for _ in range(cfg.repeats):
            best["bare"] = max(best["bare"], bare_loop(task, cfg.image_size, cfg.steps))
            best["single"] = max(best["single"], torchrl_rate(single, cfg.steps, 1))
            best["batched"] = max(best["batched"], torchrl_rate(batched, cfg.steps // cfg.batch, cfg.batch))
            loop = step_loop_rate(batched, cfg.steps // cfg.batch, cfg.batch)
            best["batched_loop"] = max(best["batched_loop"], loop)
            n = cfg.batch * cfg.workers
            best["parallel"] = max(best["parallel"], torchrl_rate(parallel, cfg.steps // cfg.batch, n))
        parallel.close()
        best["batched_vs_bare"] = best["batched"] / best["bare"]
        best["batched_loop_vs_bare"] = best["batched_loop"] / best["bare"]
        best["single_vs_bare"] = best["single"] / best["bare"]
        best["parallel_per_core"] = best["parallel"] / cfg.workers
        best["collect_fps"] = collection_rate(task, cfg.collect_episodes, cfg.workers, cfg.image_size)
        results["tasks"][task] = best
        print(
            f"{task:18s} bare {best['bare']:7.0f} | torchrl: 1 env {best['single']:6.0f} "
            f"({best['single_vs_bare']:.0%}), {cfg.batch} in 1 proc {best['batched']:6.0f} "
            f"({best['batched_vs_bare']:.0%}; step loop {best['batched_loop']:.0f}, "
            f"{best['batched_loop_vs_bare']:.0%}), "
            f"ParallelEnv {cfg.workers}x{cfg.batch} {best['parallel']:6.0f} "
            f"({best['parallel_per_core']:.0f}/core) | collect {best['collect_fps']:5.0f} frames/s  [steps/s]"
        )
    results["dmc"] = {"frame_skip": cfg.dmc_frame_skip, "macro": cfg.dmc_macro, "tasks": {}}
    for task in cfg.dmc_tasks:
        rates = dmc_rates(task, cfg.image_size, cfg.dmc_steps, cfg.repeats, cfg.dmc_frame_skip, cfg.dmc_macro)
        results["dmc"]["tasks"][task] = rates
        print(
            f"{task:18s} make_dmc {rates['make_dmc']:6.0f} | TorchRL wrapper, suite defaults "
            f"{rates['torchrl_default']:6.0f} ({rates['speedup']:.1f}x) | macro actions of "
            f"{cfg.dmc_macro}: last frame only {rates['macro_skip_render']:6.0f}, every frame "
            f"{rates['macro_render_all']:6.0f} ({rates['macro_speedup']:.1f}x)  [env steps/s, frame skip "
            f"{cfg.dmc_frame_skip}]"
        )
    write_json(Path(cfg.out), results)
    print(f"wrote {cfg.out}")


if __name__ == "__main__":
    main()
