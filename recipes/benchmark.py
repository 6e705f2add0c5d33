"""The temporal benchmark: train every method on the same demos with the same budget,
evaluate on held-out seeds, write results JSON, a markdown table and a bar chart.

    python recipes/benchmark.py                       # CPU preset, main table, into outputs/benchmark/
    python recipes/benchmark.py publish=true          # the same, and copy the table into results/
    python recipes/benchmark.py table=ablations       # the memory / imagination ablations
    python recipes/benchmark.py preset=gpu            # the larger GPU preset
    python recipes/benchmark.py only=[reactive,memoryvla]   # (re)train just these rows, keep the rest
    python recipes/benchmark.py only=[framestack4] rerun=true   # train a kept row again (new code)

The table's JSON, markdown and chart go to ``results_dir`` (``outputs/benchmark`` by
default, untracked); ``publish=true`` also copies them into ``results/``, the record
README's tables are generated from (``tools/readme_tables.py``). Resumable: a method
already in ``results_dir``'s file (for this preset, trained with the same recipe) is kept,
and training inside a method resumes from its checkpoint. Each method is trained
jointly on all the preset's tasks (one policy per method). MemoryVLA++ methods first adapt
the world model on the same demos (once per table, ``<runs>/<table>/world_model``; the
preset's ``world_model`` settings), then train with it frozen. A table with ``demos_of:
OTHER`` trains on table OTHER's demos (the same tasks) and keeps OTHER's rows of the same
recipe, marked as OTHER's runs, instead of training them again. A table's ``demo_episodes``
(per task) replaces the preset's for its demos, its ``train`` is merged into the preset's,
and its ``executions``, ``checkpoints`` and ``select_episodes`` replace the preset's. Each
row is tested with the preset's ``executions`` (how chunks become actions) on one of its
run's ``checkpoints`` (``best/``, kept during training by validating with the policy's own
execution, and ``final/``): of several pairs, the one that validates best. A kept row
tested otherwise is evaluated again from its run, without training. ``jobs`` rows train
at once (the preset's; the CPU preset's 2), each in a worker process, the cores dealt
out among the running ones (``mvla_rl.training.jobs``); the SB3 rows train after them,
alone. A ``kind: counterfactual`` row trains nothing: it tests row ``of``'s checkpoint and
execution again with ``overrides`` on top (e.g. a bank of one entry). A table with
``by_seed: NAME`` also writes ``benchmark_NAME.json`` / ``.md``: its rows grouped by method
over their seeds (``<method>_seed<k>`` rows are seed k of ``<method>``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from mvla_rl.config import WorldModelConfig
from mvla_rl.data import DemoConfig, DemoDataset, collect_demos
from mvla_rl.data.atomic import tmp_path, write_json
from mvla_rl.data.demos import task_versions
from mvla_rl.evaluation.rollout import EvalConfig, evaluate_policy
from mvla_rl.training.augment import AugmentConfig
from mvla_rl.training.checkpoint import with_defaults
from mvla_rl.training.imitation import TrainConfig, train, training_identity
from mvla_rl.training.jobs import Job, run_jobs
from mvla_rl.training.world_model import WorldModelTrainConfig, adapt_world_model

RECORD = Path(__file__).resolve().parents[1] / "results"  # the tables README is made from


def publish(files: list[Path], record: Path) -> list[Path]:
    """Copy a run's table files into the record directory (each atomically); returns the copies."""
    record.mkdir(parents=True, exist_ok=True)
    out = []
    for f in files:
        target = record / f.name
        if f.resolve() != target.resolve():
            tmp = tmp_path(target)
            shutil.copyfile(f, tmp)
            os.replace(tmp, target)
        out.append(target)
    return out


def commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def merge(a: dict, b: dict) -> dict:
    """Nested dict ``a`` updated by ``b`` (per config section)."""
    out = {k: dict(v) for k, v in a.items()}
    for k, v in b.items():
        out[k] = {**out.get(k, {}), **v}
    return out


def sb3_row(
    spec: dict, tasks: list[str], out: Path, episodes: int, demo_seeds: set[int], image_size: int
) -> dict:
    """The SB3 PPO reference: one pixel policy per task, ``spec["minutes"]`` of training each."""
    from mvla_rl.baselines.sb3_ppo import evaluate_ppo, train_ppo
    from mvla_rl.seeds import held_out_seeds

    row = {"train_minutes": 0.0, "timesteps": {}, "tasks": {}}
    for task in tasks:
        done = train_ppo(
            task, spec["minutes"], out / task, image_size=image_size, frames=spec.get("frames", 4)
        )
        row["train_minutes"] += done["train_minutes"]
        row["timesteps"][task] = done["timesteps"]
        seeds = held_out_seeds(task, episodes, exclude=demo_seeds)
        r = evaluate_ppo(out / task / "ppo.zip", task, seeds, image_size=image_size)
        row["tasks"][task] = r
        print(
            f"sb3_ppo        {task:18s} success {r['success']:6.1%} ({done['timesteps']} env steps)",
            flush=True,
        )
    return row


def recipe_of(spec: dict, base: dict, adapted: Path) -> dict:
    """A method's recipe: the SB3 spec as is, or the training settings (the preset's, with
    the method's own on top; MemoryVLA++ without a world model gets ``adapted``'s)."""
    if spec.get("kind") in ("sb3_ppo", "counterfactual"):
        return spec
    run = {**base, **{k: v for k, v in spec.items() if k != "overrides"}}
    run["overrides"] = merge(base.get("overrides", {}), spec.get("overrides", {}))
    if run.get("policy") == "memoryvla_pp" and not run.get("world_model"):
        run["world_model"] = str(adapted)  # adapted on this table's demos first
    return run


def version_tag(tasks: list[str]) -> str:
    """``_<task>-v<N>`` for each task past its first version: demos of another version of a
    task go to another directory."""
    return "".join(f"_{t}-v{v}" for t, v in sorted(task_versions(tasks).items()))


def shared_rows(results_dir: Path, other: str, preset: str, recipes: dict, versions: dict) -> dict:
    """The rows of table ``other`` (whose demos this table trains on) with this table's
    recipe for the same method name: the same run, so kept and marked with where it is
    from instead of trained again. A MemoryVLA++ row is never shared (its recipe names its
    own table's adapted world model)."""
    path = results_dir / f"benchmark_{other}.json"
    if not path.exists():
        return {}
    theirs = json.loads(path.read_text())
    if theirs.get("preset") != preset or theirs.get("task_versions", {}) != versions:
        return {}
    return {
        name: row | {"from_table": other}
        for name, row in theirs["methods"].items()
        if name in recipes and row.get("recipe") == recipes[name]
    }


def set_aside(out: Path, why: str) -> None:
    """Move a method's run directory to ``<name>.superseded`` (replacing an older one
    there), so that its rerun starts fresh and nothing is deleted."""
    if not out.exists():
        return
    aside = out.with_name(f"{out.name}.superseded")
    shutil.rmtree(aside, ignore_errors=True)
    out.rename(aside)
    print(f"{out.name}: {why}, moved to {aside}", flush=True)


def set_aside_if_stale(out: Path, recipe: dict, steps: int, rerun: bool = False) -> None:
    """``set_aside`` a run directory whose checkpoint was trained with another recipe, or,
    with ``rerun``, a finished one (``steps`` reached); an unfinished run of the same
    recipe resumes, so a rerun that stopped continues instead of starting over."""
    ckpt = out / "checkpoint.pt"
    if not ckpt.exists():
        return
    try:
        meta = torch.load(ckpt, map_location="cpu", weights_only=False, mmap=True)
        stored, step = with_defaults(meta.get("recipe"), training_identity()), meta.get("step", 0)
        stored.pop("datasets_content", None)  # the data's identity: train() itself checks it on resume
    except Exception as e:  # a damaged checkpoint is not resumable either
        stored, step = f"unreadable ({e})", 0
    if stored != recipe:
        set_aside(out, "its checkpoint was trained with another recipe")
    elif rerun and step >= steps:
        set_aside(out, "rerun=true")


def markdown(
    results: dict, tasks: list[str], stale: set[str] = frozenset(), selection: dict | None = None
) -> str:
    """The table; rows in ``stale`` (trained with another recipe than the preset's) marked †.
    A row's train minutes include its world model's adaptation (marked ‡). Unless every row
    is tested as trained (its run's best, else final, checkpoint with its own execution), a
    column says which checkpoint and execution each row was tested with (§: not chosen as
    the preset's ``selection``, e.g. a row whose run is gone)."""
    selection = selection or {"candidates": [{}], "checkpoints": None, "episodes": 0}
    many = len(selection["candidates"]) > 1
    # what each policy row was tested with (rows that predate the choice: as trained); SB3
    # acts through its own policy, with no execution
    tested = {
        n: tested_with(m.get("execution", {}))
        for n, m in results["methods"].items()
        if m.get("recipe", {}).get("kind") != "sb3_ppo"
    }
    unchosen = {  # (a counterfactual row is tested with its own overrides, on purpose)
        n
        for n in tested
        if chosen_with(results["methods"][n]) != selection
        and results["methods"][n].get("recipe", {}).get("kind") != "counterfactual"
    }
    chosen = selection["candidates"] != [{}] or selection["checkpoints"] is not None or bool(unchosen)
    head = "| method | " + " | ".join(tasks) + " | average | train min |" + (" tested |" if chosen else "")
    lines = [head, "|" + "---|" * (len(tasks) + 3 + chosen)]
    for name, m in results["methods"].items():
        minutes = f"{m['train_minutes']:.1f}"
        if "world_model_minutes" in m:
            wm = m["world_model_minutes"]
            minutes = f"{wm + m['train_minutes']:.1f} ‡ ({wm:.1f} + {minutes})"
        if m.get("jobs", 1) > 1:
            minutes += f" ×{m['jobs']}"
        rates = [m["tasks"][t]["success"] for t in tasks]
        cells = [
            f"{100 * m['tasks'][t]['success']:.0f} [{100 * m['tasks'][t]['ci95'][0]:.0f}, "
            f"{100 * m['tasks'][t]['ci95'][1]:.0f}]"
            for t in tasks
        ]
        mark = (" †" if name in stale else "") + (
            f" (table {m['from_table']}'s run)" if "from_table" in m else ""
        )
        how = f" {tested.get(name, '—')}" + (" § |" if name in unchosen else " |")
        lines.append(
            f"| {name}{mark} | "
            + " | ".join(cells)
            + f" | {100 * sum(rates) / len(rates):.1f} | {minutes} |"
            + (how if chosen else "")
        )
    if any("world_model_minutes" in m for m in results["methods"].values()):
        lines.append("\n‡ the world model's adaptation on the same demos + the policy's training")
    if any(m.get("jobs", 1) > 1 for m in results["methods"].values()):
        lines.append(
            "\n×N: trained with up to N rows at a time, each in its own process, the cores dealt out "
            "among the running ones (train min are wall clock)"
        )
    if chosen:
        how = (
            "chosen per row among the preset's `executions`"
            if many
            else f"the preset's for every row, `{describe(selection['candidates'][0])}`"
        )
        which = selection["checkpoints"] or []
        pick = (
            f"; the checkpoint, of the run's {' and '.join(f'`{c}/`' for c in which)} (`best/` kept during "
            "training by validating with the policy's own execution), the one that validates best with it"
            if len(which) > 1
            else ""
        )
        where = (
            f", by success on the first {selection['episodes']} validation seeds per task (neither demo "
            "nor test seeds)"
            if selection["episodes"]
            else ""
        )
        lines.append(
            f"\ntested: how chunks become actions (the execution), {how}{pick}{where}"
            + ("; `as trained`: the policy's own" if any("as trained" in t for t in tested.values()) else "")
            + ("; § tested otherwise, before (its run is gone, or `only` left it out)" if unchosen else "")
        )
    if stale:
        lines.append(
            "\n† trained with another recipe than the preset's current one: "
            f"`only=[{','.join(sorted(stale))}]` retrains " + ("it" if len(stale) == 1 else "them")
        )
    return "\n".join(lines) + "\n"


def by_seed(results: dict, tasks: list[str]) -> dict:
    """The table's rows grouped by method over their seeds: a row ``<method>`` or
    ``<method>_seed<k>`` is seed ``recipe.seed`` (0 by default) of ``<method>``.
    ``{"commit", "tasks", "methods": {METHOD: {"seeds": {SEED: {"train_minutes", "tasks":
    {TASK: {"success", "ci95", "episodes"}}}}}}}``."""
    methods: dict[str, dict] = {}
    for name, row in results["methods"].items():
        if row["recipe"].get("kind") == "counterfactual":
            continue
        method = re.sub(r"_seed\d+$", "", name)
        seed = str(row["recipe"].get("seed", 0))
        methods.setdefault(method, {"seeds": {}})["seeds"][seed] = {
            "train_minutes": row["train_minutes"],
            "tasks": {t: {k: row["tasks"][t][k] for k in ("success", "ci95", "episodes")} for t in tasks},
        }
    return {"commit": results["commit"], "tasks": tasks, "methods": methods}


def with_controls(view: dict, controls: dict, results_dirs: list[Path]) -> dict:
    """``view`` with the rows of other tables added, grouped by seed as ``by_seed`` groups
    them: a control trained on other tasks (a static task beside the dynamic ones), read
    from the first of ``results_dirs`` that holds its table. ``controls``: ``{TABLE: [ROW,
    ...]}``; the view's ``tasks`` gain the controls' tasks."""
    for table, rows in controls.items():
        found = [
            d / f"benchmark_{table}.json" for d in results_dirs if (d / f"benchmark_{table}.json").exists()
        ]
        if not found:
            raise FileNotFoundError(
                f"control table {table!r}: no benchmark_{table}.json in {', '.join(map(str, results_dirs))}; "
                f"run `python recipes/benchmark.py table={table}` first"
            )
        results = json.loads(found[0].read_text())
        missing = sorted(set(rows) - set(results["methods"]))
        if missing:
            raise KeyError(f"control table {table!r} ({found[0]}) has no rows {missing}; train them first")
        picked = {**results, "methods": {n: results["methods"][n] for n in rows}}
        grouped = by_seed(picked, list(next(iter(picked["methods"].values()))["tasks"]))
        view["methods"].update(grouped["methods"])
        view["tasks"] = view["tasks"] + [t for t in grouped["tasks"] if t not in view["tasks"]]
    return view


def seed_markdown(view: dict) -> str:
    """Per method and task: each seed's success, then their mean (— : a seed not trained,
    or a task the method was not trained on)."""
    tasks = view["tasks"]
    seeds = sorted({s for m in view["methods"].values() for s in m["seeds"]}, key=int)
    lines = [
        "| method | " + " | ".join(f"{t} (seeds {', '.join(seeds)})" for t in tasks) + " | mean |",
        "|---|" + "---|" * (len(tasks) + 1),
    ]
    for name, m in view["methods"].items():
        cells, means = [], []
        for t in tasks:
            rates = [
                100 * m["seeds"][s]["tasks"][t]["success"]
                if t in m["seeds"].get(s, {}).get("tasks", {})
                else None
                for s in seeds
            ]
            got = [r for r in rates if r is not None]
            if not got:
                cells.append("—")
                continue
            means.append(sum(got) / len(got))
            cells.append(
                " / ".join("—" if r is None else f"{r:.0f}" for r in rates) + f" (mean {means[-1]:.1f})"
            )
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {sum(means) / len(means):.1f} |")
    return (
        "\n".join(lines) + "\n\nSuccess % on held-out test episodes per task, per seed (— : not trained).\n"
    )


def bar_chart(results: dict, tasks: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = list(results["methods"])
    x = np.arange(len(tasks))
    width = 0.8 / max(1, len(methods))
    fig, ax = plt.subplots(figsize=(2 + 1.6 * len(tasks), 3.6))
    for i, name in enumerate(methods):
        rows = [results["methods"][name]["tasks"][t] for t in tasks]
        rate = np.array([r["success"] for r in rows]) * 100
        err = np.array([[r["success"] - r["ci95"][0], r["ci95"][1] - r["success"]] for r in rows]).T * 100
        ax.bar(x + i * width, rate, width, yerr=err, capsize=2, label=name)
    ax.set_xticks(x + width * (len(methods) - 1) / 2, tasks)
    ax.set_ylabel("success (%), 95% CI")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))  # beside, for any number of rows
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    tmp.replace(path)


WORLD_MODEL = "world model"  # the job adapting a table's world model (no method's name has a space)
TABLE_SETTINGS = ("executions", "checkpoints", "select_episodes")  # a table's own replace the preset's


def preset_for(preset: DictConfig, table: str) -> DictConfig:
    """The preset as table ``table`` runs it: the table's own ``train`` settings merged
    into the preset's (nested, as a method's ``overrides``), and its own ``executions``,
    ``checkpoints`` and ``select_episodes``, where it has them, instead of the preset's.
    The table's may add keys the preset's lack (Hydra's config is in struct mode, which
    refuses new keys), so the merge is into a plain copy."""
    own = preset.tables[table]
    out = OmegaConf.merge(OmegaConf.create(OmegaConf.to_container(preset)), {"train": own.get("train") or {}})
    for key in TABLE_SETTINGS:
        if key in own:
            out[key] = own[key]
    return out


def execution_choice(preset: DictConfig) -> dict:
    """The preset's execution candidates (config overrides that keep the weights, ``{}``:
    the checkpoint's own), the run's checkpoints to test one of (default ``best``, ``final``)
    and the validation episodes per task that choose among the pairs."""
    candidates = OmegaConf.to_container(preset.get("executions") or [{}], resolve=True)
    checkpoints = list(preset.get("checkpoints") or ["best", "final"])
    many = len(candidates) * len(checkpoints) > 1
    return {
        "candidates": candidates,
        "checkpoints": checkpoints,
        "episodes": int(preset.select_episodes) if many else 0,
    }


def chosen_with(row: dict) -> dict:
    """The choice a row was evaluated with (rows that predate it: their own execution; rows
    that predate the checkpoint choice: ``checkpoints`` None, the run's best, else final)."""
    execution = row.get("execution", {"candidates": [{}], "episodes": 0})
    return {
        "candidates": execution["candidates"],
        "checkpoints": execution.get("checkpoints"),
        "episodes": execution["episodes"],
    }


def tested_with(execution: dict) -> str:
    """A row's tested checkpoint and execution, e.g. ``final/, ensemble_chunks=1``."""
    how = describe(execution.get("chosen", {}))
    return f"{execution['checkpoint']}/, {how}" if "checkpoint" in execution else how


def describe(overrides: dict) -> str:
    """``{"execution": {"ensemble_chunks": 1}}`` -> ``ensemble_chunks=1``; ``{}`` -> ``as trained``."""
    return ", ".join(f"{k}={v}" for values in overrides.values() for k, v in values.items()) or "as trained"


def evaluate_run(
    name: str, out: Path, tasks: list[str], selection: dict, preset: DictConfig, demo_seeds: set[int]
) -> dict:
    """A trained method's row: one of its run's checkpoints with one of the preset's
    executions, the pair that validates best (of one, that one), tested on the held-out
    seeds."""
    from mvla_rl import MemoryVLAPolicy
    from mvla_rl.evaluation.selection import select_execution

    candidates = selection["candidates"]
    present = {c: out / c for c in selection["checkpoints"] if (out / c).is_dir()}
    if not present:
        raise FileNotFoundError(f"{out}: none of the checkpoints {selection['checkpoints']} (is it a run?)")
    if len(present) * len(candidates) > 1:
        execution = select_execution(
            present, tasks, candidates, selection["episodes"], preset.eval_envs, demo_seeds
        )
        rates = " / ".join(
            f"{c}/ {describe(x)} {100 * r:.1f}"
            for c, rs in execution["validation"].items()
            for x, r in zip(candidates, rs, strict=True)
        )
        print(f"{name:14s} tested {tested_with(execution)} (validation {rates})", flush=True)
    else:
        execution = {"validation": {}, "checkpoint": next(iter(present)), "chosen": candidates[0]}
    execution = {**execution, **selection}  # the preset's choice, whichever of its checkpoints the run has
    checkpoint = present[execution["checkpoint"]]
    policy = MemoryVLAPolicy.from_pretrained(checkpoint, config_overrides=execution["chosen"], seed=0)
    ecfg = EvalConfig(episodes=preset.eval_episodes, num_envs=preset.eval_envs, video_episodes=0)
    row = {"tasks": {}, "execution": execution}
    for task in tasks:
        r = evaluate_policy(policy, task, ecfg, demo_seeds)
        row["tasks"][task] = {k: r[k] for k in ("success", "ci95", "episodes", "score")}
        print(
            f"{name:14s} {task:18s} success {r['success']:6.1%} [{r['ci95'][0]:.0%}, {r['ci95'][1]:.0%}]",
            flush=True,
        )
    return row


def counterfactual_row(
    name: str, spec: dict, rows: dict, table_runs: Path, tasks: list[str], preset: DictConfig, demo_seeds: set
) -> dict | None:
    """Row ``spec["of"]``'s tested checkpoint and execution, tested again with
    ``spec["overrides"]`` on top (config changes that keep the weights: e.g. a bank of one
    entry, to see how much a task still gives away to a policy that remembers one frame).
    Kept while its row is the one it was tested from; None (said) when that row is absent."""
    of = rows.get(spec["of"])
    if of is None or "execution" not in of:
        print(f"{name}: row {spec['of']!r} is not in the table (trained): not tested", flush=True)
        return None
    source = {k: of.get(k) for k in ("recipe", "steps", "train_minutes", "execution")}
    kept = rows.get(name)
    if kept and kept.get("recipe") == spec and kept.get("source") == source:
        print(f"{name}: kept from row {spec['of']}, as it was tested from")
        return kept
    run = table_runs.parent / of.get("from_table", table_runs.name) / spec["of"]
    execution = of["execution"]
    selection = {
        "candidates": [merge(execution["chosen"], spec.get("overrides", {}))],
        "checkpoints": [execution["checkpoint"]],
        "episodes": 0,
    }
    row = evaluate_run(name, run, tasks, selection, preset, demo_seeds)
    return row | {"recipe": spec, "source": source, "train_minutes": 0.0}


def world_model_for(data: Path, out: Path, preset: DictConfig, progress: bool) -> float:
    """Adapt (or resume) the world model on the table's demos into ``out``; return its
    training minutes (all of them, across resumes), part of the method's budget."""
    spec = OmegaConf.to_container(preset.get("world_model", {}), resolve=True)
    model = WorldModelConfig(**spec.pop("model", {}))
    metrics = adapt_world_model(
        WorldModelTrainConfig(dataset=str(data), out_dir=str(out), progress=progress, model=model, **spec)
    )
    one, copy = metrics["world_model_1_step"], metrics["copy_current_frame"]
    print(f"world model: PSNR {one['psnr']:.2f} dB (copy the frame: {copy['psnr']:.2f}), {out}", flush=True)
    return metrics["train_minutes"]


def train_and_test(
    name: str,
    out: Path,
    kept_or_cfg: dict | TrainConfig,
    recipe: dict | None = None,
    *,
    tasks: list[str],
    selection: dict,
    preset: DictConfig,
    demo_seeds: set[int],
    jobs: int,
    world_model_minutes: float | None = None,
) -> dict:
    """A method's row: trained (``kept_or_cfg`` its ``TrainConfig``, ``recipe`` its
    benchmark recipe), or as kept (``kept_or_cfg`` the kept row without its results), then
    tested (``evaluate_run``). ``jobs``: the most rows trained at once on the machine,
    recorded beside the train minutes (wall clock, shared with the other rows)."""
    if isinstance(kept_or_cfg, dict):
        row = kept_or_cfg
    else:
        summary = train(kept_or_cfg)
        row = {"train_minutes": summary["train_minutes"], "steps": summary["steps"], "recipe": recipe}
        if kept_or_cfg.probe_every:  # the memory probe's "emerged at step S" (None: not within the run)
            row["memory_emerged_step"] = summary["memory_emerged_step"]
        row["jobs"] = jobs
        if world_model_minutes is not None:
            row["world_model_minutes"] = world_model_minutes
    return row | evaluate_run(name, out, tasks, selection, preset, demo_seeds)


@hydra.main(config_path="configs", config_name="benchmark", version_base="1.3")
def main(cfg: DictConfig) -> None:
    if cfg.table not in cfg.presets[cfg.preset].tables:
        raise ValueError(f"table {cfg.table!r} is not one of {sorted(cfg.presets[cfg.preset].tables)}")
    p = preset_for(cfg.presets[cfg.preset], cfg.table)
    table = p.tables[cfg.table]
    tasks = list(table.tasks)
    root = Path(cfg.runs_dir) / cfg.preset
    specs = OmegaConf.to_container(table.methods, resolve=True)
    only = list(cfg.only or specs)
    unknown = sorted(set(only) - set(specs))
    if unknown:
        raise ValueError(f"only={unknown}: not methods of table {cfg.table!r} ({sorted(specs)})")
    if table.get("by_seed") == cfg.table:
        raise ValueError(
            f"table {cfg.table!r}: by_seed={table.by_seed!r} would overwrite the table's own results "
            f"(benchmark_{cfg.table}.json); name the seed view otherwise"
        )
    demos_of = table.get("demos_of") or cfg.table
    if demos_of not in p.tables:
        raise ValueError(f"table {cfg.table!r}: demos_of={demos_of!r} is not a table ({sorted(p.tables)})")
    if list(p.tables[demos_of].tasks) != tasks:
        raise ValueError(f"table {cfg.table!r} takes table {demos_of!r}'s demos but not its tasks")
    episodes = int(p.tables[demos_of].get("demo_episodes") or p.demo_episodes)
    data = collect_demos(
        DemoConfig(
            tasks=tasks,
            episodes=episodes,
            seed=0,
            workers=2,
            image_size=p.image_size,
            out_dir=str(root / f"demos_{demos_of}_{p.image_size}px{version_tag(tasks)}"),
        ),
        progress=False,
    )
    demo_seeds = {e["seed"] for e in DemoDataset(data).card["episodes"]}
    out_json = Path(cfg.results_dir) / f"benchmark_{cfg.table}.json"
    versions = task_versions(tasks)
    results = {"preset": cfg.preset, "commit": commit(), "demo_episodes": episodes, "methods": {}}
    if versions:  # tasks past their first version; results without the key are of v0 tasks
        results["task_versions"] = versions
    if out_json.exists():
        old = json.loads(out_json.read_text())
        # a file without demo_episodes predates the key (its demos are the directory's, as now)
        was = old.get("demo_episodes", episodes)
        if old.get("preset") == cfg.preset and old.get("task_versions", {}) != versions:
            print(
                f"{out_json}: its rows are of other task versions ({old.get('task_versions', {})}): not kept"
            )
        elif old.get("preset") == cfg.preset and was == episodes:
            results["methods"], results["commit"] = old["methods"], old["commit"]  # until a row trains
        elif old.get("preset") == cfg.preset:
            print(f"{out_json}: its rows were trained on {was} demos per task, not {episodes}")
    base = OmegaConf.to_container(p.train, resolve=True)
    adapted = root / cfg.table / "world_model" / "checkpoint.pt"
    recipes = {name: recipe_of(spec, base, adapted) for name, spec in specs.items()}
    if demos_of != cfg.table:  # rows copied from that table follow it (retrained or tested again there)
        shared = shared_rows(Path(cfg.results_dir), demos_of, cfg.preset, recipes, versions)
        own = {
            n: r for n, r in results["methods"].items() if n not in shared or r.get("from_table") != demos_of
        }
        results["methods"] = shared | own
    selection = execution_choice(p)
    jobs = int(cfg.jobs or p.get("jobs") or 1)
    rows, adapting, solo, counterfactual = {}, set(), [], []  # to train or test, the preset's order
    for name, spec in specs.items():
        if name not in only:
            continue
        if spec.get("kind") == "counterfactual":  # tested after the rows, from its row's run
            counterfactual.append(name)
            continue
        run = recipes[name]
        kept = results["methods"].get(name)
        same = bool(kept) and set(kept["tasks"]) >= set(tasks) and kept.get("recipe") == run and not cfg.rerun
        out = root / kept.get("from_table", cfg.table) / name if same else root / cfg.table / name
        if same and (spec.get("kind") == "sb3_ppo" or chosen_with(kept) == selection):
            source = f"table {kept['from_table']}'s run" if "from_table" in kept else out_json
            print(f"{name}: kept from {source}")
        elif same and not (out / "summary.json").exists():  # nothing to evaluate again: not retrained
            print(f"{name}: kept; its run {out} is gone, so it is not evaluated again (rerun=true retrains)")
        elif spec.get("kind") == "sb3_ppo":
            solo.append(name)
        elif same:  # trained as kept: only evaluated again
            print(f"{name}: trained as kept ({out}); evaluated again with the preset's execution", flush=True)
            rows[name] = (name, out, {k: v for k, v in kept.items() if k not in ("tasks", "execution")})
        else:
            tcfg = TrainConfig(
                datasets=[str(data)],
                out_dir=str(out),
                progress=cfg.progress,
                **(run | {"augment": AugmentConfig(**run.get("augment", {}))}),
            )
            set_aside_if_stale(out, training_identity(tcfg), tcfg.steps, cfg.rerun)
            rows[name] = (name, out, tcfg, run)
            if run.get("world_model") == str(adapted):
                adapting.add(name)

    def record(name: str, row: dict) -> None:
        if name == WORLD_MODEL:  # its minutes go to its rows
            return
        results["methods"][name] = row
        results["commit"] = commit()
        write_json(out_json, results)

    jobs = min(jobs, len(rows) + bool(adapting))  # as many as there are (a row alone: this process)
    common = dict(tasks=tasks, selection=selection, preset=p, demo_seeds=demo_seeds, jobs=jobs)
    work = {WORLD_MODEL: Job(world_model_for, (data, adapted.parent, p, cfg.progress))} if adapting else {}
    for name, args in rows.items():
        needs = dict(after=WORLD_MODEL, result_as="world_model_minutes") if name in adapting else {}
        work[name] = Job(train_and_test, args, common, **needs)
    run_jobs(work, jobs, record)
    for name in solo:  # alone on the machine: SB3's budget is wall-clock minutes
        spec = specs[name]
        row = sb3_row(spec, tasks, root / cfg.table / name, p.eval_episodes, demo_seeds, p.image_size)
        record(name, row | {"recipe": recipes[name]})
    for name in counterfactual:
        row = counterfactual_row(
            name, specs[name], results["methods"], root / cfg.table, tasks, p, demo_seeds
        )
        if row is not None:
            record(name, row)
    order = [n for n in table.methods if n in results["methods"]]  # the preset's order, then any others
    results["methods"] = {
        n: results["methods"][n] for n in order + sorted(set(results["methods"]) - set(order))
    }
    write_json(out_json, results)
    stale = {n for n, m in results["methods"].items() if m.get("recipe") != recipes.get(n)}
    table_md = markdown(results, tasks, stale, selection)
    Path(out_json.with_suffix(".md")).write_text(table_md)
    bar_chart(results, tasks, out_json.with_suffix(".png"))
    print(table_md)
    written = [out_json.with_suffix(s) for s in (".json", ".md", ".png")]
    if table.get("by_seed"):  # the rows again, grouped by method over their seeds
        view_json = Path(cfg.results_dir) / f"benchmark_{table.by_seed}.json"
        view = by_seed(results, tasks)
        controls = OmegaConf.to_container(table.controls, resolve=True) if table.get("controls") else {}
        view = with_controls(view, controls, [Path(cfg.results_dir), RECORD])
        write_json(view_json, view)
        view_json.with_suffix(".md").write_text(seed_markdown(view))
        written += [view_json, view_json.with_suffix(".md")]
    print(f"wrote {', '.join(map(str, written))}")
    if cfg.publish:
        print(f"published {', '.join(map(str, publish(written, RECORD)))}")


if __name__ == "__main__":
    main()
