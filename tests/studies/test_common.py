"""Trials through an executor: in process, a local process pool or a Dask cluster give the same results."""

from __future__ import annotations

import numpy as np
import pytest

from multicas.errors import ConfigError
from studies.common import InlineExecutor, dask_address, executor_for, run_jobs


def _trial(seed: int) -> tuple[int, float]:
    """A stand-in for a trial: what it returns depends on its own seed only."""
    return seed, float(np.random.default_rng(seed).random())


def _fails(seed: int) -> int:
    raise ValueError(f"trial {seed} failed")


JOBS = [5, 1, 4, 2, 3]
EXPECTED = [_trial(s) for s in JOBS]


@pytest.mark.parametrize("workers", [1, 2])
def test_local_trials_come_back_in_job_order_whatever_the_workers(workers: int) -> None:
    assert run_jobs(_trial, JOBS, workers) == EXPECTED
    with executor_for("", workers, len(JOBS)) as pool:
        assert isinstance(pool, InlineExecutor) == (workers == 1)


def test_a_failing_trial_fails_the_study_in_process_too() -> None:
    with pytest.raises(ValueError, match="trial 5 failed"):
        run_jobs(_fails, JOBS, 1)
    assert run_jobs(_trial, [], 2) == []


@pytest.mark.parametrize(
    "spec", ["dask:/127.0.0.1:1", "tcp://127.0.0.1:8786", "dask://127.0.0.1", "dask://:80", "dask://h:0"]
)
def test_a_malformed_executor_is_a_config_error(spec: str) -> None:
    with pytest.raises(ConfigError, match="--executor"):
        dask_address(spec)


def test_the_dask_address_is_the_scheduler_address() -> None:
    assert dask_address("dask://127.0.0.1:8786") == "tcp://127.0.0.1:8786"


def test_trials_on_a_dask_cluster_on_loopback_give_the_same_results() -> None:
    distributed = pytest.importorskip("distributed", reason="the optional extra multicas[dask] is not installed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        port = int(str(cluster.scheduler_address).rsplit(":", 1)[1])
        assert str(cluster.scheduler_address).startswith("tcp://127.0.0.1:")
        assert run_jobs(_trial, JOBS, 1, f"dask://127.0.0.1:{port}") == EXPECTED
