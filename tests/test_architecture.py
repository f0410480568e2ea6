"""The layers import one way: predictors -> dilong_env -> agents -> benchmarks (and the CLI on top).

Every import in the packages' source, function-local ones included, is checked: a module may
import its own layer or a lower one, never a higher one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Lowest first: readers, windows and predictors; the env; agents; benchmarks and the command line.
LAYERS = ("predictors", "dilong_env", "agents", "benchmarks")


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, top-level package) of every absolute import in one file."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name.split(".")[0]) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0]))
    return found


def _upward_imports() -> list[str]:
    bad = []
    for rank, package in enumerate(LAYERS):
        for path in sorted((ROOT / package).rglob("*.py")):
            for line, target in _imports(path):
                if target in LAYERS and LAYERS.index(target) > rank:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports {target}")
    return bad


def test_no_import_points_up_a_layer() -> None:
    assert _upward_imports() == []


def test_the_check_sees_an_upward_import(tmp_path: Path) -> None:
    source = tmp_path / "x.py"
    source.write_text("def f():\n    from agents.planners import make_policy\n    import benchmarks.suite\n")
    assert _imports(source) == [(2, "agents"), (3, "benchmarks")]


@pytest.mark.parametrize("package", LAYERS)
def test_every_layer_has_source(package: str) -> None:
    assert any((ROOT / package).rglob("*.py")), f"{package} has no modules: the layer check saw nothing"
