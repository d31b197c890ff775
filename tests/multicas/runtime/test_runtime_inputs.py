"""Every broken file and bad flag is refused before a run starts: one line naming the file and key, exit 2.

The cases are the ones a run used to accept (or crash on with a traceback): an office nobody can reach,
``at = [true, 4]``, a 600 x 600 grid, huge integers, ``robots = [99]`` under fixed assignment, a non-ASCII
office letter, an empty feature list, a negative seed, an unwritable or occupied output folder.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from campus_files import tiny_campus_toml, write_campus

from multicas.cli import main

#: The tiny campus without its [dynamics] table (two cases append one of their own).
CAMPUS = tiny_campus_toml(dynamics=False)
POOL = """[pool]
assignment = "fixed"
[[operator]]
id = "op_a"
robots = [0]
[[operator]]
id = "op_b"
robots = [1]
"""


def big_grid(n: int) -> str:
    rows = [["."] * n for _ in range(n)]
    rows[0][0], rows[0][1] = "a", "b"
    return CAMPUS.replace("a . D . b\nC X X X C\nc . D . d", "\n".join(" ".join(r) for r in rows)).split(
        "[[obstacle]]"
    )[0]


#: name -> (campus text, pool text, what the one-line error must contain).
FILE_CASES = {
    "unreachable office": (
        CAMPUS.replace("c . D . d", "c . D . d\nX X X X X\ne X X X X"),
        POOL,
        "grid line 5: office 'e' at [4, 0] cannot be reached",
    ),
    "bool in at": (CAMPUS.replace("at = [0, 2]", "at = [true, 2]"), POOL, "obstacle[0].at"),
    "600 x 600 grid": (big_grid(600), POOL, "larger than 200 cells on a side"),
    "110 x 110 grid": (big_grid(110), POOL, "110 x 110 cells is more than 10000"),
    "door_hold_steps 2**63-1": (
        CAMPUS + "[dynamics]\ndoor_hold_steps = 9223372036854775807\n",
        POOL,
        "dynamics.door_hold_steps",
    ),
    "bool in traffic_entry": (
        CAMPUS + "[dynamics]\ntraffic_entry = [true, false, false]\n",
        POOL,
        "dynamics.traffic_entry: expected numbers",
    ),
    "non-ASCII office letter": (CAMPUS.replace("a . D . b", "\u00e9 . D . b"), POOL, "grid line 1: unknown token"),
    "empty global feature": (
        CAMPUS.replace('time_of_day = ["morning", "evening"]', "time_of_day = []"),
        POOL,
        ("features.global.time_of_day: expected at least one value"),
    ),
    "response_steps 2**63-1": (CAMPUS, POOL + "response_steps = 9223372036854775807\n", "op_b.response_steps"),
    "robots = [99]": (CAMPUS, POOL.replace("robots = [1]", "robots = [99]"), "operator op_b.robots: robot 99"),
    "robots = [true]": (CAMPUS, POOL.replace("robots = [1]", "robots = [true]"), "operator op_b.robots"),
    "robot twice": (CAMPUS, POOL.replace("robots = [1]", "robots = [0]"), "robot 0 is served by op_a"),
    "deep nesting": (CAMPUS + "x = " + "[" * 3000 + "]" * 3000 + "\n", POOL, "campus.toml"),
}


#: Flags that must be refused before a run, and what the one error line says.
BAD_FLAGS = [
    (["--log-level", "LOUD", "run"], "--log-level"),
    (["run", "--seed", "-1"], "--seed"),
    (["run", "--seed", "99999999999999999999"], "--seed"),
    (["run", "--robots", "1000"], "--robots"),
    (["run", "--episodes", "0"], "--episodes"),
    (["run", "--max-cycles", "10000000"], "--max-cycles"),
    (["run", "--resume"], "--resume needs --out"),
    (["run", "--run-id", "a/b", "--transport", "memory"], "run id"),
    (["run", "--transport", "zenoh", "--operators-at", "tcp/10.0.0.1:7447"], "outside 127.0.0.0/8"),
]


def cli(argv: list[str]) -> int:
    """``multicas ARGV`` in process: its exit code (argparse exits with SystemExit(2) on usage errors)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_a_broken_file_is_one_line_naming_file_and_key(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    campus_text, pool_text, expected = FILE_CASES[case]
    write_campus(tmp_path, campus_text)
    (tmp_path / "pool.toml").write_text(pool_text, encoding="utf-8")
    started = time.monotonic()
    code = main(
        [
            "run",
            "--campus",
            str(tmp_path / "campus.toml"),
            "--pool",
            str(tmp_path / "pool.toml"),
            "--robots",
            "2",
            "--episodes",
            "1",
            "--transport",
            "memory",
            "--out",
            str(tmp_path / "out"),
            "--quiet",
        ]
    )
    line = _one_error_line(capsys)
    assert code == 2
    assert expected in line
    assert "campus.toml" in line or "pool.toml" in line
    assert time.monotonic() - started < 5.0  # refused up front, not after building a model
    assert not (tmp_path / "out" / "metrics.csv").exists()


def test_the_file_cases_are_valid_without_their_fault(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_campus(tmp_path, CAMPUS)
    (tmp_path / "pool.toml").write_text(POOL, encoding="utf-8")
    argv = ["run", "--campus", str(tmp_path / "campus.toml"), "--pool", str(tmp_path / "pool.toml")]
    argv += ["--robots", "2", "--episodes", "1", "--transport", "memory", "--out", str(tmp_path / "out"), "--quiet"]
    assert main(argv) == 0
    assert (tmp_path / "out" / "metrics.csv").is_file()


@pytest.mark.parametrize(("argv", "expected"), BAD_FLAGS, ids=[" ".join(argv) for argv, _ in BAD_FLAGS])
def test_bad_flags_are_one_line_and_exit_2(
    argv: list[str], expected: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = cli([*argv, "--out", str(tmp_path / "out")] if argv[0] == "run" and "--resume" not in argv else argv)
    line = _one_error_line(capsys)
    assert code == 2
    assert expected in line


def test_an_unwritable_out_is_refused_before_the_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x", encoding="utf-8")
    started = time.monotonic()
    code = main(["run", "--transport", "memory", "--campus", "small", "--out", str(blocker / "out"), "--quiet"])
    line = _one_error_line(capsys)
    assert code == 2
    assert "cannot write there" in line or "exists and is not a folder" in line
    assert time.monotonic() - started < 5.0


def test_an_occupied_out_is_refused_and_overwrite_replaces_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    argv = ["run", "--campus", "small", "--robots", "1", "--episodes", "1", "--transport", "memory", "--quiet"]
    argv += ["--profile", "counts", "--out", str(out)]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(argv) == 2
    assert "not empty" in _one_error_line(capsys)
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    assert main([*argv, "--overwrite"]) == 0
    assert (out / "notes.txt").read_text(encoding="utf-8") == "mine"  # only the run's own files are replaced
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("x", encoding="utf-8")
    capsys.readouterr()
    assert main([*argv[:-1], str(other), "--overwrite"]) == 2
    assert "not a multicas run folder" in _one_error_line(capsys)
    assert (other / "thesis.tex").is_file()


@pytest.mark.parametrize("argv", [["discovery", "--seed", "abc"], ["operators", "--seed", "-1"]], ids=" ".join)
def test_service_flags_are_one_line(argv: list[str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "multicas.cli", *argv], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "--seed" in lines[0]
