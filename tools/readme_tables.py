"""README's result and speed tables, generated from ``results/*.json``.

    python tools/readme_tables.py           # rewrite the tables in README.md
    python tools/readme_tables.py --check   # exit 1 if README.md's tables differ from the JSON

A table sits between ``<!-- table:NAME -->`` and ``<!-- /table -->``; ``TABLES`` says
which JSON and which rows make it. ``tests/test_readme.py`` runs the check, so README's
figures cannot drift from the results the benchmark wrote.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
sys.path.insert(0, str(ROOT))

from mvla_rl.data.demos import task_label  # noqa: E402

# name: (results file, rows to show (None: all), the command that reproduces it)
TABLES = {
    "shell": (  # every arm's one-entry retest is in the JSON; the learned arm's shown
        "benchmark_shell.json",
        [
            "reactive",
            "reactive_dense16_foresight_mean_norm",
            "memoryvla_dense16_length4",
            "memoryvla_dense16_length4_seed1",
            "memoryvla_dense16_length4_seed2",
            "memoryvla_dense16_length4_foresight_mean_norm_seed1",
            "memoryvla_dense16_length4_foresight_mean_norm_seed2",
            "memoryvla_dense16_length4_foresight_mean_norm_seed3",
            "memoryvla_dense16_length4_mean_norm_seed1",
            "memoryvla_dense16_length4_foresight4_mean_norm_seed1",
            "memoryvla_dense16_length4_foresight4_mean_norm_seed2",
            "memoryvla_dense16_length4_foresight4_mean_norm_seed3",
            "memoryvla_dense16_length4_foresight4_mean_norm_seed2_one_entry",
            "memoryvla_dense16_length4_foresight4_mean_norm_repeat1_seed1",
            "memoryvla",
        ],
        "python recipes/benchmark.py table=shell",
    ),
    "imagination": ("benchmark_imagination.json", None, "python recipes/benchmark.py table=imagination"),
}
# name: (results file of a table's seed view, the command that reproduces it)
SEED_TABLES = {
    "seeds": ("benchmark_seeds.json", "python recipes/benchmark.py table=joint"),
    "imagination_seeds": (
        "benchmark_imagination_seeds.json",
        "python recipes/benchmark.py table=imagination_grounded",
    ),
}
COST = ("bench_cost.json", "python recipes/bench_cost.py")
COST_ROWS = {
    "reactive": "reactive",
    "framestack8": "framestack8",
    "memoryvla": "MemoryVLA",
    "memoryvla_pp": "MemoryVLA++",
}


ORDER = ["reactive", "framestack4", "framestack8", "lstm", "memoryvla", "memoryvla_pp", "sb3_ppo"]


def _ordered(names: list[str]) -> list[str]:
    """Baselines first, then the memory methods, each family with its variants, a row's
    ``_one_entry`` retest right after it."""

    def key(name: str) -> tuple[int, str, bool]:
        base = name.removesuffix("_one_entry")
        family = max((f for f in ORDER if base == f or base.startswith(f + "_")), key=len, default=None)
        return (ORDER.index(family) if family else len(ORDER), base, name != base)

    return sorted(names, key=key)


def _pct(x: float) -> str:
    return f"{100 * x:.0f}"


def benchmark_table(name: str) -> str:
    file, rows, command = TABLES[name]
    data = json.loads((ROOT / "results" / file).read_text())
    methods = data["methods"]
    tasks = list(next(iter(methods.values()))["tasks"])
    recorded = data.get("task_versions", {})
    lines = [
        "| method | " + " | ".join(task_label(t, recorded.get(t, 0)) for t in tasks) + " | average |",
        "|---|" + "---|" * (len(tasks) + 1),
    ]
    for method in rows or _ordered(list(methods)):
        m = methods[method]
        cells = [
            f"{_pct(m['tasks'][t]['success'])} [{_pct(lo)}, {_pct(hi)}]"
            for t in tasks
            for lo, hi in [m["tasks"][t]["ci95"]]
        ]
        mean = sum(m["tasks"][t]["success"] for t in tasks) / len(tasks)
        lines.append(f"| {method} | " + " | ".join(cells) + f" | {100 * mean:.1f} |")
    episodes = next(iter(methods.values()))["tasks"][tasks[0]]["episodes"]
    lines.append("")
    lines.append(
        f"Success % [95% CI] on {episodes} held-out test episodes per task; `{command}` "
        f"(results/{file}, with each row's recipe and its code's commit)."
    )
    return "\n".join(lines)


def seed_table(name: str) -> str:
    """A table's seed view (``by_seed``): each method's success per task and seed, then the means."""
    from recipes.benchmark import seed_markdown

    file, command = SEED_TABLES[name]
    view = json.loads((ROOT / "results" / file).read_text())
    return seed_markdown(view).rstrip("\n") + f" `{command}` (results/{file})."


def speed_table() -> str:
    file, command = COST
    d = json.loads((ROOT / "results" / file).read_text())
    lines = [
        "| policy | training step (GFLOP) | training step (s) | call, batch 1 (ms) | call, batch 8 (ms) |",
        "|---|---|---|---|---|",
    ]
    for key, label in COST_ROWS.items():
        step = d["train_step"][key]
        one, eight = d["latency_ms"]["batch1"][key], d["latency_ms"]["batch8"][key]
        lines.append(f"| {label} | {step['gflop']:.1f} | {step['seconds']:.2f} | {one:.0f} | {eight:.0f} |")
    step = d["train_step"]
    paper, once = step["memoryvla_visual_first"], step["memoryvla_repeat1"]
    fr, tr, pr = d["flops_ratio"], d["time_ratio"], d["paper_scale_flops_ratio"]
    threads = ", ".join(f"{n} at batch {b.removeprefix('batch')}" for b, n in d["latency_threads"].items())
    lines += [
        "",
        f"Training: 8 windows x 8 frames at 32 px; MemoryVLA with the paper's visual-first LM "
        f"{paper['gflop']:.1f} GFLOP, {paper['seconds']:.2f} s; with `policy.action.repeat=1` "
        f"{once['gflop']:.1f} GFLOP, {once['seconds']:.2f} s (it does not learn the memory in as many "
        f"steps: docs/findings.md). Calls: 64 px, a full memory bank. "
        f"Batch 1: memory {tr['memory']:.2f}x the reactive call's time ({fr['memory']:.2f}x its FLOPs), "
        f"imagination {tr['imagination']:.2f}x MemoryVLA's ({fr['imagination']:.2f}x); at paper scale "
        f"(a 7B-sized LM, 256 perceptual tokens) the FLOPs are {pr['memory']:.3f}x and "
        f"{pr['imagination']:.2f}x. Training on {d['threads']} threads, calls on the faster of "
        f"{' or '.join(map(str, d['config']['call_threads']))} ({threads}), matmul "
        f"{d['matmul_gflops']:.0f} GFLOP/s; "
        f"`{command}` (results/{file}).",
    ]
    return "\n".join(lines)


def demo_table() -> str:
    """``make demo``'s last report (results/demo.json): each policy's success and training time."""
    d = json.loads((ROOT / "results" / "demo.json").read_text())
    lines = ["| policy | " + d["task"] + " | training (min) |", "|---|---|---|"]
    for name, m in d["methods"].items():
        lo, hi = m["ci95"]
        lines.append(f"| {name} | {_pct(m['success'])} [{_pct(lo)}, {_pct(hi)}] | {m['train_minutes']:.1f} |")
    lines += [
        "",
        f"Success % [95% CI] on {d['episodes']} held-out episodes; {d['minutes']:.1f} minutes in all "
        f"(demos, training side by side, tests) on 2 cores; `{d['command']}` (results/demo.json).",
    ]
    return "\n".join(lines)


def table(name: str) -> str:
    if name == "speed":
        return speed_table()
    if name in SEED_TABLES:
        return seed_table(name)
    return demo_table() if name == "demo" else benchmark_table(name)


def render(text: str) -> str:
    """``text`` with every table block regenerated."""

    def block(match: re.Match) -> str:
        return f"<!-- table:{match.group(1)} -->\n{table(match.group(1))}\n<!-- /table -->"

    return re.sub(r"<!-- table:(\w+) -->\n.*?<!-- /table -->", block, text, flags=re.S)


def main(argv: list[str]) -> int:
    text = README.read_text()
    new = render(text)
    if "--check" in argv:
        if new != text:
            print("README.md's tables differ from results/*.json: run python tools/readme_tables.py")
            return 1
        return 0
    README.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
