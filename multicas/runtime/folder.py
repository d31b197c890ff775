"""A run's output folder: one run per folder, checked before the run starts, written as episodes finish.

* :func:`prepare_out` refuses a non-empty folder unless the caller says what to do with the run in it:
  ``resume`` (continue it) or ``overwrite`` (delete the files a run writes, then start afresh; other
  files are left alone, and a non-empty folder that is not a run folder is never touched). It then
  checks that the folder can be written, before anything else happens.
* :class:`RunFiles` appends every finished episode's rows to ``metrics.csv``, ``discoveries.csv`` and
  ``baselines.csv`` (flushed each episode), and writes ``config.json`` (with the run's ``status``),
  ``summary.md`` and the plots when the run ends, however it ends.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from multicas.errors import ConfigError
from multicas.report import read_csv
from multicas.runtime.config import RunConfig

#: What to do with a folder that holds a run already.
EXISTING: tuple[str, ...] = ("refuse", "resume", "overwrite")
RESUME_FILE = "resume.pkl"
#: Every file a run writes (``--overwrite`` deletes exactly these).
RUN_FILES: tuple[str, ...] = (
    "config.json",
    "metrics.csv",
    "discoveries.csv",
    "baselines.csv",
    "feedback.sqlite",
    "feedback.sqlite-wal",
    "feedback.sqlite-shm",
    "credentials",
    "summary.md",
    "regret.png",
    "level_optimality.png",
    "signals.png",
    RESUME_FILE,
    RESUME_FILE + ".tmp",
    "config.json.tmp",
    "metrics.csv.tmp",
    "discoveries.csv.tmp",
    "baselines.csv.tmp",
)
#: Files a launcher (``multicas launch``) puts in the run folder before the run starts: the credentials of
#: its pieces and the discovery service's store. A folder holding only these counts as empty.
LAUNCH_FILES: tuple[str, ...] = (
    "credentials",
    "credentials.d",
    "discovery.sqlite",
    "discovery.sqlite-wal",
    "discovery.sqlite-shm",
)
#: Settings a resumed run may change: how many episodes in all (more than it finished).
RESUMABLE_CHANGES = ("episodes", "out")


def prepare_out(out: Path, existing: str, keep: Sequence[str | Path] = ()) -> bool:
    """Check (and create) the output folder; returns whether a run is resumed from it.

    ``keep``: files the run reads (its ``--credentials``), which ``overwrite`` leaves in place even where
    they have the name of a file a run writes.

    Raises:
        ConfigError: the folder holds something and ``existing`` does not say what to do, it is not a
            run folder, ``resume`` finds no resume point, or the folder cannot be created or written.
    """
    if existing not in EXISTING:
        raise ConfigError(f"existing must be one of {', '.join(EXISTING)}, got {existing!r}")
    where = f"--out {out}"
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{where}: exists and is not a folder")
    entries = sorted(p.name for p in out.iterdir() if p.name not in LAUNCH_FILES) if out.is_dir() else []
    resume = False
    if entries:
        if existing == "refuse":
            raise ConfigError(f"{where}: the folder is not empty; give --resume to continue its run or --overwrite")
        if "config.json" not in entries:
            raise ConfigError(f"{where}: not empty and not a multicas run folder (no config.json); not touching it")
        if existing == "overwrite":
            kept = {Path(path).resolve() for path in keep if str(path)}
            for name in RUN_FILES:
                if (out / name).resolve() in kept:
                    continue
                with contextlib.suppress(FileNotFoundError):
                    (out / name).unlink()
        elif RESUME_FILE not in entries:
            raise ConfigError(f"{where}: no resume point ({RESUME_FILE}): the run finished no episode; use --overwrite")
        else:
            resume = True
    elif existing == "resume":
        raise ConfigError(f"{where}: there is no run to resume")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".multicas-write-check"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"{where}: cannot write there: {err.strerror or err}") from err
    return resume


def stored_config(out: Path) -> RunConfig:
    """The RunConfig in ``out/config.json``.

    Raises:
        ConfigError: the file is missing, not JSON, or not a run's configuration.
    """
    path = out / "config.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path}: cannot read the run's configuration: {err}") from err
    names = {f.name for f in fields(RunConfig)}
    if not isinstance(data, dict) or not names & set(data):
        raise ConfigError(f"{path}: not a multicas run configuration")
    data.setdefault("ga2m_search", True)  # a run stored before the setting existed always searched
    try:
        return RunConfig(**{k: v for k, v in data.items() if k in names})
    except TypeError as err:
        raise ConfigError(f"{path}: {err}") from err


def check_resumable(config: RunConfig, stored: RunConfig, done: int, source: Path) -> None:
    """A resumed run must be the stored one, with at least ``done`` episodes.

    Raises:
        ConfigError: naming the first setting that differs, or too few episodes.
    """
    mine, theirs = asdict(config), asdict(stored)
    for name, value in mine.items():
        if name not in RESUMABLE_CHANGES and value != theirs[name]:
            flag = "--" + name.replace("_", "-")
            raise ConfigError(f"--resume: {flag} {value!r} differs from the run's {theirs[name]!r} ({source})")
    if config.episodes < done:
        raise ConfigError(f"--resume: --episodes {config.episodes}: the run in {source.parent} finished {done}")


def _cell(value: object) -> object:
    return round(value, 6) if isinstance(value, float) else value


def _typed(text: str) -> object:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            continue
    return text


class RunFiles:
    """The CSV files of a run, appended to as episodes finish (see the module docstring).

    Args:
        out: the prepared output folder.
        tables: file name -> its columns.
        keep_through: resuming: keep the rows of episodes up to this one and drop the others; None
            starts every file afresh.
    """

    def __init__(self, out: Path, tables: Mapping[str, Sequence[str]], keep_through: int | None = None) -> None:
        self.out = out
        self.tables = dict(tables)
        self.kept: dict[str, list[dict[str, object]]] = {name: [] for name in tables}
        for name, columns in self.tables.items():
            path = out / name
            if keep_through is not None and path.is_file():
                rows = [r for r in read_csv(path) if int(r["episode"]) <= keep_through]
                self.kept[name] = [{k: _typed(v) for k, v in r.items()} for r in rows]
                self._rewrite(path, columns, rows)
            else:
                self._rewrite(path, columns, [])

    @staticmethod
    def _rewrite(path: Path, columns: Sequence[str], rows: Iterable[Mapping[str, object]]) -> None:
        tmp = path.with_name(path.name + ".tmp")
        with tmp.open("w", newline="", encoding="utf-8") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        os.replace(tmp, path)

    def append(self, name: str, rows: Sequence[Mapping[str, object]]) -> None:
        """Append rows to one file and flush it (floats rounded to 6 decimals, as :func:`write_csv` does)."""
        if not rows:
            return
        with (self.out / name).open("a", newline="", encoding="utf-8") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(self.tables[name]), extrasaction="ignore")
            for row in rows:
                writer.writerow({k: _cell(v) for k, v in row.items()})
            fh.flush()


def write_config(out: Path, body: Mapping[str, Any]) -> None:
    """Write ``config.json`` atomically (a crash leaves the old one or the new one, never half of one)."""
    tmp = out / "config.json.tmp"
    tmp.write_text(json.dumps(dict(body), indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, out / "config.json")
