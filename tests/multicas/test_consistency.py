"""Tests of the consistency estimates (multicas.consistency) on synthetic door feedback of the tiny campus."""

from __future__ import annotations

import math

from operator_helpers import door_log

from multicas.campus import Campus
from multicas.consistency import format_consistency, operator_consistency


def test_noise_is_estimated_from_each_operators_own_answers(tiny_campus: Campus) -> None:
    log = door_log(tiny_campus, {"a": lambda f: f["region"] == "b1"}, 2000, seed=5, noise=0.2)
    rows, _ = operator_consistency(tiny_campus, log.records(), with_types=False)
    (row,) = rows
    assert row["answered"] == 2000
    assert 0.07 < float(str(row["noise_estimate"])) < 0.13  # noise / 2 = 0.1: half the coin flips agree
    assert math.isnan(float(str(row["agreement"])))  # nobody to agree with
    assert row["type"] == ""


def test_agreement_tells_agreeing_from_opposite_operators(tiny_campus: Campus) -> None:
    same = door_log(tiny_campus, {"a": lambda f: f["region"] == "b1", "b": lambda f: f["region"] == "b1"}, 1500)
    rows, alpha = operator_consistency(tiny_campus, same.records(), with_types=True)
    assert all(float(str(r["agreement"])) > 0.8 for r in rows)
    assert alpha > 0.8
    assert {r["type"] for r in rows} == {"t0"}
    opposite = door_log(tiny_campus, {"a": lambda f: f["region"] == "b1", "b": lambda f: f["region"] == "b2"}, 1500)
    rows, alpha = operator_consistency(tiny_campus, opposite.records(), with_types=True)
    assert all(float(str(r["agreement"])) < -0.5 for r in rows)
    assert alpha < -0.5
    assert {r["type"] for r in rows} == {"t0", "t1"}
    assert "pool agreement" in format_consistency(rows, alpha)
