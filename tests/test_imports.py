"""No import circles between the project's modules; every recipe and tool imports."""

from __future__ import annotations

from tools.check_imports import cycles, module_graph


def test_the_modules_import_without_circles():
    graph = module_graph()
    assert "mvla_rl.policy" in graph and "envs.torchrl_env" in graph  # it read the tree
    assert cycles(graph) == []


def test_the_checker_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c"]]


def test_every_recipe_and_tool_imports():
    """A name moved to another module fails here, not in a recipe run of the slow tier."""
    import importlib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    names = [f"{d}.{p.stem}" for d in ("recipes", "tools") for p in sorted((root / d).glob("*.py"))]
    assert "recipes.finetune_rl" in names and "tools.readme_tables" in names
    for name in names:
        importlib.import_module(name)
