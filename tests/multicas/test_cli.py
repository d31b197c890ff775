"""Tests of multicas.cli: ``multicas run`` writes every output; bad flags and broken files are one line, exit 2."""

from __future__ import annotations

import subprocess
import sys

import pytest
from campus_files import write_campus

from multicas.cli import main

pytestmark = pytest.mark.zenoh


def test_cli_run_writes_every_output_file(tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(
        [
            "run",
            "--episodes",
            "3",
            "--robots",
            "3",
            "--campus",
            "small",
            "--profile",
            "counts",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    for name in (
        "config.json",
        "metrics.csv",
        "discoveries.csv",
        "feedback.sqlite",
        "summary.md",
        "level_optimality.png",
        "signals.png",
    ):
        assert (out / name).is_file(), name
    printed = capsys.readouterr().out
    assert "robot_2" in printed
    assert "op_cautious" in printed


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "--robots", "zero"],
        ["run", "--no-such-flag"],
        ["run", "--discovery", "sometimes"],
        ["run", "--campus", "/no/such/campus.toml"],
        ["run", "--robots", "0"],
        ["study", "no-such-study"],
    ],
    ids=" ".join,
)
def test_bad_flags_exit_2_with_one_line(argv):
    proc = subprocess.run([sys.executable, "-m", "multicas.cli", *argv], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "error" in lines[0]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('name = "x"\ngrid = """\na . Q\n"""\n', "grid line"),
        ("this is [ not toml", "broken.toml"),
    ],
    ids=["unknown-grid-token", "not-toml"],
)
def test_a_broken_campus_file_exits_2_with_one_line(tmp_path, text, expected):
    path = write_campus(tmp_path, text, "broken.toml")
    proc = subprocess.run(
        [sys.executable, "-m", "multicas.cli", "run", "--campus", str(path), "--transport", "memory"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(path) in lines[0]
    assert expected in lines[0]


def test_matplotlib_warnings_do_not_reach_stderr_but_multicas_warnings_do():
    # A stale font cache makes matplotlib warn on every plot ("findfont: Font family ... not found"), which
    # put 21 lines before a command's one-line error; its errors still show.
    script = (
        "import logging\n"
        "from multicas.transport.process import configure_logging\n"
        "configure_logging('WARNING', zenoh_errors=False)\n"
        "logging.getLogger('matplotlib.font_manager').warning('findfont: Font family not found')\n"
        "logging.getLogger('matplotlib').error('a matplotlib error')\n"
        "logging.getLogger('multicas.runtime').warning('a multicas warning')\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "findfont" not in proc.stderr
    assert "a matplotlib error" in proc.stderr
    assert "a multicas warning" in proc.stderr
