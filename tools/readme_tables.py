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

# name: (results file, rows to show (None: all), the command that reproduces it)
TABLES = {
    "main": ("benchmark_main.json", None, "python recipes/benchmark.py table=main"),
    "main_5000": ("benchmark_main_5000.json", None, "python recipes/benchmark.py table=main_5000"),
    "shell": (
        "benchmark_shell.json",
        ["memoryvla", "memoryvla_seed1", "reactive", "memoryvla_frame_aug", "reactive_frame_aug"],
        "python recipes/benchmark.py table=shell",
    ),
    "imagination": ("benchmark_imagination.json", None, "python recipes/benchmark.py table=imagination"),
}
SPEED = ("bench_policy_speed.json", "python recipes/bench_policy_speed.py")
SPEED_ROWS = {
    "reactive": "reactive",
    "memoryvla_step16": "MemoryVLA (bank full, 16 entries)",
    "memoryvla_pp": "MemoryVLA++ (world model every call)",
    "memoryvla_pp_refresh4": "MemoryVLA++ (world model every 4th call)",
}


ORDER = ["reactive", "framestack4", "framestack8", "lstm", "memoryvla", "memoryvla_pp", "sb3_ppo"]


def _ordered(names: list[str]) -> list[str]:
    """Baselines first, then the memory methods, each family with its variants."""
    rank = {n: i for i, n in enumerate(ORDER)}
    return sorted(names, key=lambda n: (rank.get(n.split("_5000")[0], len(ORDER)), n))


def _pct(x: float) -> str:
    return f"{100 * x:.0f}"


def benchmark_table(name: str) -> str:
    file, rows, command = TABLES[name]
    data = json.loads((ROOT / "results" / file).read_text())
    methods = data["methods"]
    tasks = list(next(iter(methods.values()))["tasks"])
    lines = [
        "| method | " + " | ".join(tasks) + " | average |",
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


def speed_table() -> str:
    file, command = SPEED
    data = json.loads((ROOT / "results" / file).read_text())
    lines = ["| policy call | batch 1 (ms) | batch 8 (ms) |", "|---|---|---|"]
    for key, label in SPEED_ROWS.items():
        one, eight = data["batch1"]["latency_ms"][key], data["batch8"]["latency_ms"][key]
        lines.append(f"| {label} | {one:.0f} | {eight:.0f} |")
    lines.append("")
    lines.append(
        f"{data['image_size']} px, {data['threads']} threads; `{command}` (results/{file}, which also "
        "holds the FLOP counts and the ratios)."
    )
    return "\n".join(lines)


def table(name: str) -> str:
    return speed_table() if name == "speed" else benchmark_table(name)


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
