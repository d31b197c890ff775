"""What every study shares: its command line, its trials on an executor, means with error bars.

A study declares its arguments as a frozen dataclass whose fields carry their help text in
``metadata["help"]`` (see :func:`arg`); :func:`parse_args` turns every field into a flag
(``trials`` -> ``--trials``; booleans are switches) with that help and the default shown.

Trials run through a :class:`concurrent.futures.Executor` (:func:`executor_for`): in this process
(one job), a local process pool (``--jobs N``), or an existing Dask cluster (``--executor
dask://HOST:PORT``, the optional extra ``multicas[dask]``). Every trial carries its own seed and its own
run id (the prefix of its Zenoh keys), and results come back in job order, so where the trials run never
changes a result.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any, ParamSpec, TypeVar

import numpy as np

from multicas.errors import ConfigError
from multicas.report import nanmean
from multicas.transport.process import OneLineParser

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

ArgsT = TypeVar("ArgsT", bound="DataclassInstance")
JobT = TypeVar("JobT")
ResultT = TypeVar("ResultT")
P = ParamSpec("P")
T = TypeVar("T")

#: The scheme of ``--executor`` for an existing Dask cluster.
DASK_SCHEME = "dask://"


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


class InlineExecutor(Executor):
    """An executor that runs each job at once, in this process (one job at a time)."""

    def submit(self, fn: Callable[P, T], /, *args: P.args, **kwargs: P.kwargs) -> Future[T]:
        future: Future[T] = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as err:  # handed to the caller through the future, as any executor does
            future.set_exception(err)
        return future


def dask_address(spec: str) -> str:
    """``tcp://HOST:PORT`` for ``dask://HOST:PORT``.

    Raises:
        ConfigError: not of that form.
    """
    rest = spec[len(DASK_SCHEME) :] if spec.startswith(DASK_SCHEME) else ""
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536 or "/" in host:
        raise ConfigError(f"--executor must be empty (a local process pool) or dask://HOST:PORT, got {spec!r}")
    return f"tcp://{host}:{port}"


@contextlib.contextmanager
def executor_for(spec: str, workers: int, jobs: int = 0) -> Iterator[Executor]:
    """The executor a study's trials run on (see the module docstring).

    Args:
        spec: "" for this machine, or ``dask://HOST:PORT`` for the scheduler of an existing Dask cluster.
        workers: local worker processes (``--jobs``); 1 runs the trials in this process.
        jobs: the number of trials (0 = unknown); no more local workers than trials are started.

    Raises:
        ConfigError: a malformed ``spec``, or Dask is not installed (``pip install 'multicas[dask]'``).
    """
    if spec:
        address = dask_address(spec)
        try:
            from distributed import Client
        except ImportError as err:
            raise ConfigError("--executor dask://... needs Dask: pip install 'multicas[dask]'") from err
        client = Client(address, timeout=30, set_as_default=False)
        try:
            yield client.get_executor(pure=False)
        finally:
            client.close()
        return
    workers = max(1, min(workers, os.cpu_count() or 1, jobs or workers))
    if workers == 1:
        yield InlineExecutor()
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        yield pool


def run_jobs(
    function: Callable[[JobT], ResultT], jobs: Sequence[JobT], workers: int, executor: str = ""
) -> list[ResultT]:
    """``function`` over ``jobs`` in order, on the executor of ``executor`` and ``workers`` (see
    :func:`executor_for`).

    Results come back in job order, and every job carries its own seed, so neither the number of workers
    nor the executor ever changes a result.
    """
    if not jobs:
        return []
    with executor_for(executor, workers, len(jobs)) as pool:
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
