"""Tests of multicas.runtime.folder: the output folder is checked before a run, and written as episodes finish."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import pytest

from multicas.errors import ConfigError
from multicas.report import read_csv
from multicas.runtime.config import RunConfig
from multicas.runtime.folder import (
    RESUME_FILE,
    RUN_FILES,
    RunFiles,
    check_resumable,
    prepare_out,
    stored_config,
    write_config,
)

TABLES = {"metrics.csv": ("episode", "robot", "regret"), "discoveries.csv": ("episode", "features")}


def run_folder(out: Path, *, resume_point: bool = True) -> Path:
    """A folder as a run leaves it: its files, a resume point (optionally) and a file of the user's."""
    out.mkdir()
    for name in ("config.json", "metrics.csv", "summary.md", "feedback.sqlite", "feedback.sqlite-wal"):
        (out / name).write_text("x", encoding="utf-8")
    if resume_point:
        (out / RESUME_FILE).write_bytes(b"pickle")
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    return out


# --- prepare_out ----------------------------------------------------------------------------------
def test_a_new_or_empty_folder_is_created_and_started(tmp_path: Path) -> None:
    out = tmp_path / "a" / "b" / "run"
    assert prepare_out(out, "refuse") is False
    assert out.is_dir()
    assert list(out.iterdir()) == []  # the write check leaves nothing behind
    assert prepare_out(out, "overwrite") is False  # empty: nothing to overwrite


def test_a_folder_with_a_run_is_refused_unless_told_what_to_do(tmp_path: Path) -> None:
    out = run_folder(tmp_path / "run")
    with pytest.raises(ConfigError, match="the folder is not empty; give --resume to continue its run or --overwrite"):
        prepare_out(out, "refuse")
    assert (out / "metrics.csv").is_file()


def test_resume_continues_a_run_that_left_a_resume_point(tmp_path: Path) -> None:
    out = run_folder(tmp_path / "run")
    assert prepare_out(out, "resume") is True
    assert (out / "metrics.csv").read_text(encoding="utf-8") == "x"  # nothing is touched
    bare = run_folder(tmp_path / "bare", resume_point=False)
    with pytest.raises(ConfigError, match=r"no resume point \(resume.pkl\): the run finished no episode"):
        prepare_out(bare, "resume")


@pytest.mark.parametrize("where", ["missing", "empty"])
def test_resume_needs_a_run(tmp_path: Path, where: str) -> None:
    out = tmp_path / "run"
    if where == "empty":
        out.mkdir()
    with pytest.raises(ConfigError, match="there is no run to resume"):
        prepare_out(out, "resume")


def test_overwrite_keeps_the_credentials_the_run_reads(tmp_path: Path) -> None:
    out = run_folder(tmp_path / "run")
    (out / "credentials").write_text("given", encoding="utf-8")
    assert prepare_out(out, "overwrite", keep=[str(out / "credentials")]) is False
    assert sorted(p.name for p in out.iterdir()) == ["credentials", "notes.txt"]
    (out / "config.json").write_text("x", encoding="utf-8")
    assert prepare_out(out, "overwrite") is False  # not read by the new run: it writes its own
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_overwrite_deletes_exactly_the_files_a_run_writes(tmp_path: Path) -> None:
    out = run_folder(tmp_path / "run")
    assert prepare_out(out, "overwrite") is False
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert {"config.json", "feedback.sqlite-wal", RESUME_FILE, "summary.md"} <= set(RUN_FILES)
    assert "notes.txt" not in RUN_FILES


@pytest.mark.parametrize("existing", ["refuse", "resume", "overwrite"])
def test_a_folder_that_is_not_a_run_folder_is_never_touched(tmp_path: Path, existing: str) -> None:
    out = tmp_path / "photos"
    out.mkdir()
    (out / "metrics.csv").write_text("precious", encoding="utf-8")
    with pytest.raises(ConfigError, match="folder is not empty" if existing == "refuse" else "no config.json"):
        prepare_out(out, existing)
    assert (out / "metrics.csv").read_text(encoding="utf-8") == "precious"


def test_bad_choices_files_and_unwritable_folders_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="existing must be one of refuse, resume, overwrite"):
        prepare_out(tmp_path / "run", "append")
    a_file = tmp_path / "file"
    a_file.write_text("", encoding="utf-8")
    with pytest.raises(ConfigError, match="exists and is not a folder"):
        prepare_out(a_file, "refuse")
    with pytest.raises(ConfigError, match="cannot write there"):
        prepare_out(a_file / "run", "refuse")  # a folder below a file cannot be created
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(ConfigError, match="cannot write there"):
            prepare_out(locked, "refuse")


# --- config.json and resuming ---------------------------------------------------------------------
def config(**kw: object) -> RunConfig:
    base: dict[str, object] = {"campus": "small", "robots": 2, "episodes": 8, "seed": 4, "profile": "counts"}
    return RunConfig(**{**base, "transport": "memory", **kw})  # type: ignore[arg-type]


def test_the_written_config_is_read_back_as_the_run_config(tmp_path: Path) -> None:
    mine = config(out=str(tmp_path))
    write_config(tmp_path, {**dataclasses.asdict(mine), "status": "complete", "episodes_done": 8})
    assert not (tmp_path / "config.json.tmp").exists()
    assert json.loads((tmp_path / "config.json").read_text(encoding="utf-8"))["status"] == "complete"
    assert stored_config(tmp_path) == mine  # the extra keys of the run's state are not settings
    write_config(tmp_path, {"robots": 3, "ga2m_search": False})
    assert stored_config(tmp_path) == RunConfig(robots=3)  # replaced whole


def test_a_run_stored_before_the_search_setting_resumes_with_the_search_it_ran(tmp_path: Path) -> None:
    """Before ``ga2m_search`` existed every GA2M profile of a run searched: a resumed old run must too."""
    write_config(tmp_path, {"robots": 3})
    assert stored_config(tmp_path) == RunConfig(robots=3, ga2m_search=True)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (None, "cannot read the run's configuration"),
        ("{", "cannot read the run's configuration"),
        ("[1, 2]", "not a multicas run configuration"),
        ('{"name": "holiday"}', "not a multicas run configuration"),
    ],
)
def test_a_config_that_is_missing_or_not_a_runs_is_refused(tmp_path: Path, text: str | None, message: str) -> None:
    if text is not None:
        (tmp_path / "config.json").write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=message):
        stored_config(tmp_path)


def test_a_resumed_run_may_only_grow_its_episodes_and_move(tmp_path: Path) -> None:
    stored, source = config(out="old"), tmp_path / "config.json"
    check_resumable(config(out="new", episodes=20), stored, done=5, source=source)
    check_resumable(config(out="old", episodes=5), stored, done=5, source=source)
    with pytest.raises(ConfigError, match=r"--resume: --robots 3 differs from the run's 2"):
        check_resumable(dataclasses.replace(stored, robots=3), stored, done=5, source=source)
    with pytest.raises(ConfigError, match=r"--operator-model 'pooled' differs from the run's 'mixture'"):
        check_resumable(dataclasses.replace(stored, operator_model="pooled"), stored, done=5, source=source)
    with pytest.raises(ConfigError, match=rf"--episodes 4: the run in {tmp_path} finished 5"):
        check_resumable(config(episodes=4), stored, done=5, source=source)


# --- RunFiles -------------------------------------------------------------------------------------
def test_run_files_start_with_headers_and_append_flushed_rounded_rows(tmp_path: Path) -> None:
    files = RunFiles(tmp_path, TABLES)
    assert (tmp_path / "metrics.csv").read_text(encoding="utf-8") == "episode,robot,regret\n"
    files.append("metrics.csv", [{"episode": 0, "robot": "robot_0", "regret": 1 / 3, "unlisted": 7}])
    files.append("metrics.csv", [])
    files.append("discoveries.csv", [{"episode": 0, "features": "size+mechanism"}])
    assert read_csv(tmp_path / "metrics.csv") == [{"episode": "0", "robot": "robot_0", "regret": "0.333333"}]
    assert read_csv(tmp_path / "discoveries.csv") == [{"episode": "0", "features": "size+mechanism"}]
    assert files.kept == {"metrics.csv": [], "discoveries.csv": []}
    assert not list(tmp_path.glob("*.tmp"))


def test_run_files_afresh_drop_old_rows_and_resumed_keep_the_finished_episodes(tmp_path: Path) -> None:
    old = RunFiles(tmp_path, TABLES)
    old.append("metrics.csv", [{"episode": e, "robot": "robot_0", "regret": e / 2} for e in range(4)])
    resumed = RunFiles(tmp_path, TABLES, keep_through=1)
    assert [r["episode"] for r in read_csv(tmp_path / "metrics.csv")] == ["0", "1"]
    assert resumed.kept["metrics.csv"] == [
        {"episode": 0, "robot": "robot_0", "regret": 0.0},
        {"episode": 1, "robot": "robot_0", "regret": 0.5},
    ]  # typed again, as the run's own rows were
    assert resumed.kept["discoveries.csv"] == []
    resumed.append("metrics.csv", [{"episode": 2, "robot": "robot_0", "regret": 9}])
    assert [r["episode"] for r in read_csv(tmp_path / "metrics.csv")] == ["0", "1", "2"]
    RunFiles(tmp_path, TABLES)  # a new run: only the headers
    assert read_csv(tmp_path / "metrics.csv") == []


def test_resuming_without_the_file_starts_it_afresh(tmp_path: Path) -> None:
    files = RunFiles(tmp_path, {"baselines.csv": ("episode", "name")}, keep_through=3)
    assert files.kept == {"baselines.csv": []}
    assert (tmp_path / "baselines.csv").read_text(encoding="utf-8") == "episode,name\n"
