"""The README stays true: its test command is what .ci/run runs, and every flag it names exists."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
COMMANDS = (
    ["-m", "multicas.cli", "run"],
    ["-m", "multicas.cli", "operators"],
    ["-m", "multicas.cli", "router"],
    ["-m", "multicas.cli", "discovery"],
    ["-m", "multicas.cli", "credentials"],
    ["-m", "multicas.cli", "launch"],
    ["-m", "multicas.cli", "world"],
    ["-m", "multicas.cli", "agent"],
    *(
        ["-m", "multicas.cli", "study", name]
        for name in ("reproduce-seed", "operator-consistency", "shared-vs-per-robot")
    ),
    *([str(ROOT / "benchmarks" / name)] for name in ("fuzz_services.py", "soak.py", "distributed.py", "learning.py")),
)


def _help(command: list[str]) -> str:
    proc = subprocess.run([sys.executable, *command, "--help"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    return proc.stdout + proc.stderr


def test_ci_runs_exactly_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert "pip install -e '.[test]' && python -m pytest -q" in README
    assert "pip install --quiet -e '.[test]' && python -m pytest -q" in ci


def test_every_flag_the_readme_names_exists():
    helps = "\n".join(_help(c) for c in COMMANDS)
    flags = set(re.findall(r"(?<![\w-])--[a-z][a-z-]*[a-z]", README))
    missing = sorted(f for f in flags if f not in helps)
    assert not missing, missing
