"""The shape of the code base: no import cycle, no overlong module, no pointer to documents we do not ship.

The import graph counts every import statement of the project's packages (module level, inside
functions and under ``TYPE_CHECKING`` alike): a cycle that only works because one side imports lazily
is still two modules that cannot be understood apart.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("multicas", "envs", "operators", "studies")
MAX_LINES = 450
#: Design documents that live outside this repository; source must state the fact instead.
OUTSIDE_DOCUMENTS = re.compile(r"(ecosystem|pycas-notes|architecture|domain|style)\.md|shared/design|shared/reference")
HISTORY = re.compile(r"\bissue \d+\b|\bin issue\b|\bclosing note\b", re.IGNORECASE)


def source_files() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py") if "__pycache__" not in p.parts)


def module_of(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_of(p): p for p in source_files()}


def resolve(name: str) -> str | None:
    """The project module an imported dotted name refers to (the longest existing prefix)."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in MODULES:
            return candidate
    return None


def imports_of(path: Path) -> set[str]:
    module = module_of(path)
    is_package = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = module.split(".")
                parts = parts[: len(parts) - node.level + (1 if is_package else 0)]
                base = ".".join([*parts, *([node.module] if node.module else [])])
            names = [f"{base}.{alias.name}" for alias in node.names]
        for name in names:
            target = resolve(name)
            if target is not None and target != module:
                found.add(target)
    return found


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` (as a path that returns to its start), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_there_is_no_import_cycle() -> None:
    graph = {module: imports_of(path) for module, path in MODULES.items()}
    assert len(graph) > 40
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


@pytest.mark.parametrize("path", source_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_no_module_is_longer_than_the_limit(path: Path) -> None:
    lines = len(path.read_text(encoding="utf-8").splitlines())
    assert lines <= MAX_LINES, f"{path.relative_to(REPO)} has {lines} lines (at most {MAX_LINES})"


@pytest.mark.parametrize("path", source_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_source_points_at_no_document_outside_the_repository_and_tells_no_history(path: Path) -> None:
    text = path.read_text(encoding="utf-8")
    assert not OUTSIDE_DOCUMENTS.search(text), OUTSIDE_DOCUMENTS.search(text)
    assert not HISTORY.search(text), HISTORY.search(text)


def suite_files() -> list[Path]:
    return sorted(p for p in (REPO / "tests").rglob("*.py") if "__pycache__" not in p.parts)


def test_test_modules_have_unique_names_and_the_test_folders_are_no_packages() -> None:
    """tests/ has no __init__.py (tests/multicas would shadow the real package), so pytest imports every test
    module (and helper) by its basename: two files with the same name in different folders would collide."""
    assert [p.relative_to(REPO) for p in suite_files() if p.name == "__init__.py"] == []
    names = [p.name for p in suite_files() if p.name != "conftest.py"]  # pytest keeps conftests apart itself
    assert sorted({n for n in names if names.count(n) > 1}) == []


def test_no_test_module_is_longer_than_the_limit() -> None:
    long = {
        str(p.relative_to(REPO)): n for p in suite_files() if (n := len(p.read_text("utf-8").splitlines())) > MAX_LINES
    }
    assert long == {}
