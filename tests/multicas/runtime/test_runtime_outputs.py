"""Tests of multicas.runtime.outputs: the run folder holds every output file, with the expected rows."""

from __future__ import annotations

import csv
import json

import pytest

from multicas.runtime import METRIC_COLUMNS, RunConfig, run


def test_outputs_are_written(tmp_path):
    out = tmp_path / "run"
    config = RunConfig(campus="small", pool="default", robots=2, episodes=3, seed=0, transport="memory", out=str(out))
    result = run(config, progress=False)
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
    with (out / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == METRIC_COLUMNS
    assert len(rows) == 3 * 2
    assert json.loads((out / "config.json").read_text())["robots"] == 2
    assert result.operators  # per-operator statistics for the summary table


@pytest.mark.parametrize("model", ["per-operator", "mixture"])
def test_a_run_with_an_operator_model_writes_the_operators_consistency(tmp_path, model):
    out = tmp_path / model
    config = RunConfig(
        campus="small",
        pool="default",
        robots=2,
        episodes=12,
        seed=1,
        profile="counts",
        transport="memory",
        operator_model=model,
        out=str(out),
    )
    result = run(config, progress=False)
    with (out / "operators.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["operator"] for r in rows] == ["op_cautious", "op_daytime", "op_paper"]
    assert all(int(r["answered"]) > 0 for r in rows)
    assert all((r["type"] != "") == (model == "mixture") for r in rows)
    assert sum(int(r["answered"]) for r in rows) == len(result.records)
    assert "Krippendorff" in (out / "summary.md").read_text()
    with (out / "discoveries.csv").open() as fh:
        found = list(csv.DictReader(fh))
    assert all(d["explains"] for d in found)
    assert json.loads((out / "config.json").read_text())["operator_model"] == model
