"""What every study shares: its command line, its trials on worker processes, means with error bars.

A study declares its arguments as a frozen dataclass whose fields carry their help text in
``metadata["help"]`` (see :func:`arg`); :func:`parse_args` turns every field into a flag
(``trials`` -> ``--trials``; booleans are switches) with that help and the default shown.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from multicas.report import nanmean
from multicas.transport.process import OneLineParser

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

ArgsT = TypeVar("ArgsT", bound="DataclassInstance")
JobT = TypeVar("JobT")
ResultT = TypeVar("ResultT")


def arg(default: Any, help: str) -> Any:
    """A dataclass field with a default and the help line of its flag."""
    return dataclasses.field(default=default, metadata={"help": help})


def parse_args(cls: type[ArgsT], argv: Sequence[str], *, prog: str, description: str) -> ArgsT:
    """Parse ``argv`` into ``cls`` (a dataclass of study arguments); usage errors are one line, exit 2."""
    parser = OneLineParser(prog=prog, description=description)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        help_text = f.metadata.get("help", "")
        if f.type in ("bool", bool):
            parser.add_argument(flag, action="store_true", help=help_text)
        else:
            kind = int if f.type in ("int", int) else float if f.type in ("float", float) else str
            parser.add_argument(flag, type=kind, default=f.default, help=f"{help_text} (default %(default)s)")
    return cls(**vars(parser.parse_args(list(argv))))


def run_jobs(function: Callable[[JobT], ResultT], jobs: Sequence[JobT], workers: int) -> list[ResultT]:
    """``function`` over ``jobs`` in order, on up to ``workers`` processes (in this process when 1).

    Results come back in job order, and every job carries its own seed, so the number of workers never
    changes a result.
    """
    workers = max(1, min(workers, os.cpu_count() or 1, len(jobs) or 1))
    if workers == 1:
        return [function(job) for job in jobs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(function, jobs))


def mean_se(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard error over axis 0 (trials), ignoring NaN."""
    values = np.asarray(values, dtype=float)
    mean = nanmean(values, axis=0)
    n = np.sum(~np.isnan(values), axis=0)
    dev = np.where(np.isnan(values), 0.0, values - mean) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        se = np.sqrt(dev.sum(axis=0) / np.maximum(n - 1, 1)) / np.sqrt(np.maximum(n, 1))
    return mean, np.where(n > 1, se, 0.0)


def tail_mean(series: np.ndarray, tail: int = 10) -> tuple[float, float]:
    """Mean and standard error over trials (rows) of each trial's mean over its last ``tail`` values."""
    if series.size == 0:
        return math.nan, math.nan
    per_trial = nanmean(series[:, -tail:], axis=1)
    per_trial = per_trial[~np.isnan(per_trial)]
    if per_trial.size == 0:
        return math.nan, math.nan
    se = float(np.std(per_trial, ddof=1) / np.sqrt(per_trial.size)) if per_trial.size > 1 else 0.0
    return float(np.mean(per_trial)), se


def number(value: str) -> float:
    """A CSV cell as a float (empty and "nan" are NaN)."""
    return float(value) if value not in ("", "nan") else math.nan


def write_json(path: Path, rows: Sequence[Mapping[str, object]]) -> None:
    """Write rows as a JSON list (NaN as null, floats rounded to 6 decimals)."""

    def clean(value: object) -> object:
        if isinstance(value, float):
            return None if math.isnan(value) else round(value, 6)
        return value

    path.write_text(json.dumps([{k: clean(v) for k, v in row.items()} for row in rows], indent=1) + "\n")
