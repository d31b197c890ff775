"""The honesty boundary: the CAS core never imports the simulator (envs) or the operators' true rules.

Only ``multicas/runtime*.py`` (or a ``multicas/runtime/`` package) and ``multicas/cli.py`` wire the core
to ``envs`` and ``operators``; only ``multicas/cli.py`` reaches ``studies``.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import envs
import multicas
import operators

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "multicas"
FORBIDDEN = ("envs", "operators")


def is_wiring(path: Path) -> bool:
    """Files allowed to import envs and operators."""
    rel = path.relative_to(PACKAGE)
    if rel.parts[0] == "runtime":
        return True
    return len(rel.parts) == 1 and (rel.name.startswith("runtime") or rel.name == "cli.py")


def core_files() -> list[Path]:
    files = sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)
    return [p for p in files if not is_wiring(p)]


def module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def imported_modules(path: Path) -> set[str]:
    """Every absolute module a file of the package imports."""
    return imports_in(path.read_text(encoding="utf-8"), module_name(path), path.name == "__init__.py")


def imports_in(source: str, module: str, is_package: bool = False) -> set[str]:
    """Modules imported by ``source`` (the text of ``module``): import and from-import statements anywhere,
    relative imports resolved, and literal ``importlib.import_module`` / ``__import__`` calls."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                found.add(".".join([*base, node.module] if node.module else base))
            elif node.module:
                found.add(node.module)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                found.add(node.args[0].value)
    return found


def top_level(name: str) -> str:
    return name.split(".")[0]


def test_there_are_core_files_and_wiring_files() -> None:
    names = {module_name(p) for p in core_files()}
    assert {"multicas.ssp", "multicas.planning", "multicas.cas", "multicas.domain", "multicas.feedback"} <= names
    assert not any(n.startswith(("multicas.runtime", "multicas.cli")) for n in names)


@pytest.mark.parametrize("path", core_files(), ids=lambda p: str(p.relative_to(REPO)))
def test_core_file_imports_neither_envs_nor_operators(path: Path) -> None:
    bad = sorted(m for m in imported_modules(path) if top_level(m) in FORBIDDEN)
    assert bad == [], f"{path.relative_to(REPO)} imports {bad}: only multicas/runtime*.py and multicas/cli.py may"


@pytest.mark.parametrize(
    "path", [*core_files(), *(p for p in PACKAGE.glob("runtime*.py"))], ids=lambda p: str(p.relative_to(REPO))
)
def test_only_the_cli_reaches_studies(path: Path) -> None:
    assert not any(top_level(m) == "studies" for m in imported_modules(path))


def test_the_import_check_sees_every_import_form() -> None:
    source = (
        "import operators.pool\nfrom envs import parallel_env\nimport importlib\n"
        "x = importlib.import_module('operators.truth')\ny = __import__('envs.campus_delivery')\n"
        "def f():\n    from operators import pool\n"
        "from . import ssp\nfrom ..transport import keys\n"
    )
    found = imports_in(source, "multicas.transport.router")
    assert {m for m in found if top_level(m) in FORBIDDEN} == {
        "operators.pool",
        "envs",
        "operators.truth",
        "envs.campus_delivery",
        "operators",
    }
    assert "multicas.transport" in found
    assert imports_in("from . import x", "multicas.transport", is_package=True) == {"multicas.transport"}
    assert imports_in("from .x import y", "multicas.transport.router") == {"multicas.transport.x"}
    assert imports_in("from ..x import y", "multicas.transport.router") == {"multicas.x"}


def test_importing_the_core_loads_neither_envs_nor_operators(tmp_path: Path) -> None:
    modules = [module_name(p) for p in core_files()]
    script = (
        "import importlib, json, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('envs', 'operators', 'studies'))))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1]) == []


def test_packages_are_imported_from_this_repository() -> None:
    for package in (multicas, envs, operators):
        assert package.__file__ is not None
        assert Path(package.__file__).resolve().is_relative_to(REPO), package.__file__
