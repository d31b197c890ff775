"""End-to-end tests of the run loop (in-process transport; the Zenoh wiring is tested separately)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from multicas.errors import ConfigError
from multicas.runtime import METRIC_COLUMNS, RunConfig, run


def _lo(result, robot="robot_0"):
    return [m["level_optimality_all"] for m in result.metrics if m["robot"] == robot]


def test_the_standard_loop_learns_on_the_small_campus():
    """Issue 2: 40 episodes, one robot, no discovery: all-states level-optimality ends above its start."""
    config = RunConfig(campus="small", pool="paper", robots=1, episodes=40, seed=3, discovery="off", transport="memory")
    first = run(config, progress=False)
    lo = _lo(first)
    assert len(lo) == 40
    assert lo[-1] > lo[0]
    assert first.metrics[-1]["signals_cumulative"] > 0
    second = run(config, progress=False)
    assert json.dumps(first.metrics) == json.dumps(second.metrics)  # seeded and deterministic (NaN-safe)


def test_discovery_finds_the_door_features_and_beats_the_standard_cas():
    base = {"campus": "small", "pool": "paper", "robots": 1, "episodes": 40, "seed": 1, "transport": "memory"}
    modified = run(RunConfig(discovery="shared", **base), progress=False)
    standard = run(RunConfig(discovery="off", **base), progress=False)
    added = {f for d in modified.discoveries for f in str(d["features"]).split("+")}
    assert {"size", "mechanism"} <= added
    assert not added & {"color", "street"}  # distractors
    assert _lo(modified)[-1] > _lo(standard)[-1]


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


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"robots": 0}, "--robots"),
        ({"episodes": 0}, "--episodes"),
        ({"discovery": "sometimes"}, "--discovery"),
        ({"task": "ab"}, "--task"),
    ],
)
def test_bad_run_config_is_a_clear_error(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        RunConfig(**kwargs)


def test_unknown_task_office_is_a_clear_error():
    with pytest.raises(ConfigError, match="no office 'z'"):
        run(RunConfig(campus="small", task="a:z", transport="memory", episodes=1), progress=False)


LEARNING_OUTPUTS = (
    "signals",
    "signals_cumulative",
    "active_features",
    "incurred_cost",
    "expected_cost",
    "steps",
    "reached_goal",
    "start",
    "goal",
    "operator_wait_steps",
)


def test_feeding_the_truth_random_numbers_changes_no_learning_output(monkeypatch: pytest.MonkeyPatch) -> None:
    """The learner never reads the answer key: scrambling it changes the metrics, and nothing the robots do."""
    import operators.truth as truth

    config = RunConfig(
        campus="small", pool="default", robots=2, episodes=15, seed=2, profile="counts", transport="memory"
    )
    honest = run(config, progress=False)
    original = truth.TrueFeedback.__init__

    def scrambled(self: truth.TrueFeedback, *args: object, **kwargs: object) -> None:
        original(self, *args, **kwargs)
        self.p_yes = np.random.default_rng(99).random(self.p_yes.shape)

    monkeypatch.setattr(truth.TrueFeedback, "__init__", scrambled)
    fooled = run(config, progress=False)
    assert honest.discoveries == fooled.discoveries
    for a, b in zip(honest.metrics, fooled.metrics, strict=True):
        assert {k: a[k] for k in LEARNING_OUTPUTS} == {k: b[k] for k in LEARNING_OUTPUTS}
    assert [m["policy_regret"] for m in honest.metrics] != [m["policy_regret"] for m in fooled.metrics]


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


def test_an_unknown_operator_model_is_a_config_error():
    with pytest.raises(ConfigError, match="--operator-model must be one of"):
        RunConfig(operator_model="crowd")
