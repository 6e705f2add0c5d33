"""Import circles between the project's modules: ``python -m tools.check_imports``.

Walks the module-level imports of ``mvla_rl`` and ``envs`` (importing ``a.b.c`` runs ``a``
and ``a.b`` first, so package ``__init__`` files count) and prints every cycle; exits 1
if there is one. Imports inside functions are not followed: they run after every module
is loaded.
"""

from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mvla_rl", "envs")


def module_graph() -> dict[str, set[str]]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            modules[name] = path
    graph: dict[str, set[str]] = defaultdict(set)
    for name, path in modules.items():
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            else:
                continue
            for target in targets:
                parts = target.split(".")
                for i in range(1, len(parts) + 1):
                    dep = ".".join(parts[:i])
                    if dep in modules and dep != name and not name.startswith(dep + "."):
                        graph[name].add(dep)
        graph.setdefault(name, set())
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    found, seen = [], set()

    def visit(node: str, stack: list[str]) -> None:
        seen.add(node)
        stack.append(node)
        for dep in sorted(graph[node]):
            if dep in stack:
                found.append(stack[stack.index(dep) :])
            elif dep not in seen:
                visit(dep, stack)
        stack.pop()

    for node in sorted(graph):
        if node not in seen:
            visit(node, [])
    return found


def main() -> int:
    found = cycles(module_graph())
    for cycle in found:
        print(" -> ".join([*cycle, cycle[0]]))
    print(f"{len(found)} import circles")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
