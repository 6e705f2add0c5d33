"""The README's quickstart runs as written, and prints what it says it prints."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _quickstart() -> str:
    text = README.read_text()
    match = re.search(r"<!-- quickstart[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert match, "README has no quickstart block"
    return match.group(1)


def test_the_quickstart_is_at_most_ten_lines_and_runs():
    code = _quickstart()
    assert len([line for line in code.splitlines() if line.strip()]) <= 10
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README quickstart", "exec"), {})
    printed = out.getvalue().strip()
    claimed = re.search(r"print\(.*\)\s*#\s*(\[[^\]]*\])", code).group(1)
    assert printed == claimed  # the memory bank was carried step to step


def test_the_readme_tables_are_the_results_json_and_the_readme_stays_short():
    from tools.readme_tables import render

    text = README.read_text()
    assert render(text) == text, (
        "README's tables differ from results/*.json: run python tools/readme_tables.py"
    )
    blocks = re.findall(r"<!-- table:(\w+) -->\n(.*)", text)
    assert blocks and all(first.startswith("| ") for _, first in blocks), blocks  # every block is filled
    assert len(text.splitlines()) <= 250


def test_the_readme_names_only_files_and_recipes_that_exist():
    root = README.parent
    text = README.read_text()
    for path in set(re.findall(r"(?:recipes|tools|docs|results)/[\w./-]+\.(?:py|md|json|png)", text)):
        if "*" not in path:
            assert (root / path).exists(), path
