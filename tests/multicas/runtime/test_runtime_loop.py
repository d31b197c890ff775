"""End-to-end tests of the run loop (in-process transport; the Zenoh wiring is tested separately)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from multicas.runtime import RunConfig, run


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
