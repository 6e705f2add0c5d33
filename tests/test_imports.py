"""No import circles between the project's modules."""

from __future__ import annotations

from tools.check_imports import cycles, module_graph


def test_the_modules_import_without_circles():
    graph = module_graph()
    assert "mvla_rl.policy" in graph and "envs.torchrl_env" in graph  # it read the tree
    assert cycles(graph) == []


def test_the_checker_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c"]]
