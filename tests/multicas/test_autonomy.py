"""Tests of multicas.autonomy: cost model, initial kappa, level mask and the gated kappa update."""

from __future__ import annotations

import numpy as np
import pytest

from multicas.autonomy import CostModel, KappaUpdate, initial_allowed_levels, level_mask, update_allowed_levels
from multicas.campus import Campus
from multicas.domain import build_domain
from multicas.errors import ConfigError
from multicas.types import N_ACTIONS, N_LEVELS, OPEN


def update_one(
    kappa: int,
    p_approve: float,
    p_no_override: float,
    q: tuple[float, float, float, float],
    persistence: float = 1.0,
    seed: int = 0,
) -> int:
    """kappa after one update of a single flagged state-action (state 0, action open)."""
    levels = np.full((1, N_ACTIONS), N_LEVELS - 1, dtype=np.int8)
    levels[0, OPEN] = kappa
    flagged = np.zeros((1, N_ACTIONS), dtype=bool)
    flagged[0, OPEN] = True
    feedback = np.ones((1, N_ACTIONS, 2))
    feedback[0, OPEN] = (p_approve, p_no_override)
    q_values = np.zeros((1, N_ACTIONS, N_LEVELS))
    q_values[0, OPEN] = q
    new = update_allowed_levels(
        levels, flagged, feedback, q_values, np.random.default_rng(seed), KappaUpdate(persistence=persistence)
    )
    assert (np.delete(new[0], OPEN) == N_LEVELS - 1).all()  # unflagged actions untouched
    return int(new[0, OPEN])


def test_cost_model_defaults_and_validation() -> None:
    costs = CostModel()
    assert costs.human_cost == (10.0, 2.0, 1.0, 0.0)
    assert costs.override_cost == 10.0
    assert costs.autonomy_cost == (0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ConfigError, match="human_cost must be 4 non-negative numbers"):
        CostModel(human_cost=(1.0, 2.0, 3.0))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="autonomy_cost"):
        CostModel(autonomy_cost=(0.0, -1.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="override_cost"):
        CostModel(override_cost=-1.0)


@pytest.mark.parametrize("name", ["raise_gate", "lower_gate", "persistence"])
def test_kappa_update_settings_must_be_probabilities(name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        KappaUpdate(**{name: 1.5})
    assert getattr(KappaUpdate(), name) in (0.95, 0.25, 0.75)


def test_initial_kappa_on_reference(reference_campus: Campus) -> None:
    domain = build_domain(reference_campus)
    kappa = initial_allowed_levels(domain.flagged)
    assert kappa.shape == (836, N_ACTIONS)
    assert kappa.dtype == np.int8
    assert (kappa[domain.flagged] == 1).all()  # {0, 1} for open at closed doors and cross at crosswalks
    assert (kappa[~domain.flagged] == 3).all()  # every level elsewhere
    assert (kappa == 1).sum() == 212


def test_level_mask() -> None:
    kappa = np.array([[0, 1, 2, 3]], dtype=np.int8)
    mask = level_mask(kappa)
    assert mask.shape == (1, 4, N_LEVELS)
    np.testing.assert_array_equal(mask[0], np.tril(np.ones((4, 4), dtype=bool)))


def test_raises_to_3_only_when_no_override_is_likely_enough() -> None:
    prefer_3 = (40.0, 30.0, 20.0, 10.0)
    assert update_one(2, 0.99, 0.96, prefer_3) == 3
    assert update_one(2, 0.99, 0.95, prefer_3) == 3  # the gate is inclusive
    assert update_one(2, 0.99, 0.949, prefer_3) == 2  # never raises to 3 below the gate
    assert update_one(1, 0.99, 0.99, prefer_3) == 2  # one step at a time


def test_lowers_to_0_only_when_approval_is_unlikely_enough() -> None:
    prefer_0 = (10.0, 20.0, 30.0, 40.0)
    assert update_one(1, 0.2, 0.2, prefer_0) == 0
    assert update_one(1, 0.25, 0.2, prefer_0) == 0  # inclusive
    assert update_one(1, 0.26, 0.2, prefer_0) == 1  # never lowers to 0 above the gate
    assert update_one(3, 0.1, 0.99, prefer_0) == 2  # one step at a time
    # Blocked from 0, it may still move the other way if that is better than staying.
    assert update_one(1, 0.5, 0.5, (10.0, 30.0, 20.0, 40.0)) == 2


def test_withdraws_3_when_the_estimate_falls_below_the_gate() -> None:
    prefer_3 = (40.0, 30.0, 20.0, 10.0)
    assert update_one(3, 0.99, 0.97, prefer_3) == 3
    assert update_one(3, 0.99, 0.90, prefer_3) == 2
    # Forced: even with persistence 0, for every seed.
    assert {update_one(3, 0.99, 0.90, prefer_3, persistence=0.0, seed=s) for s in range(20)} == {2}


def test_persistence_zero_means_no_move_unless_forced() -> None:
    assert update_one(1, 0.1, 0.1, (10.0, 20.0, 30.0, 40.0), persistence=0.0) == 1
    assert update_one(2, 0.99, 0.99, (40.0, 30.0, 20.0, 10.0), persistence=0.0) == 2
    assert update_one(1, 0.9, 0.9, (40.0, 30.0, 20.0, 10.0), persistence=0.0) == 1


def test_stays_when_the_current_level_is_preferred() -> None:
    assert update_one(2, 0.99, 0.99, (40.0, 30.0, 10.0, 20.0)) == 2


def random_case(seed: int, n: int = 200) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    flagged = rng.random((n, N_ACTIONS)) < 0.3
    kappa = np.where(flagged, rng.integers(0, N_LEVELS, (n, N_ACTIONS)), N_LEVELS - 1).astype(np.int8)
    feedback = rng.uniform(0.0, 1.0, (n, N_ACTIONS, 2))
    q = rng.uniform(0.0, 10.0, (n, N_ACTIONS, N_LEVELS))
    return kappa, flagged, feedback, q


@pytest.mark.parametrize("seed", range(5))
def test_random_updates_respect_every_rule(seed: int) -> None:
    kappa, flagged, feedback, q = random_case(seed)
    before = kappa.copy()
    new = update_allowed_levels(kappa, flagged, feedback, q, np.random.default_rng(seed))
    np.testing.assert_array_equal(kappa, before)  # the input is not changed
    assert new.dtype == kappa.dtype
    assert (np.abs(new.astype(int) - kappa) <= 1).all()
    assert (new[~flagged] == kappa[~flagged]).all()
    assert ((new >= 0) & (new < N_LEVELS)).all()
    raised_to_3 = (new == 3) & (kappa < 3)
    assert (feedback[..., 1][raised_to_3] >= 0.95).all()
    kept_3 = flagged & (new == 3)
    assert (feedback[..., 1][kept_3] >= 0.95).all()  # 3 is withdrawn below the gate
    lowered_to_0 = (new == 0) & (kappa > 0)
    assert (feedback[..., 0][lowered_to_0] <= 0.25).all()
    assert (new != kappa).any()


def test_deterministic_for_a_seeded_rng_and_persistence_is_a_probability() -> None:
    kappa, flagged, feedback, q = random_case(7, n=2000)
    settings = KappaUpdate(persistence=0.5)
    first = update_allowed_levels(kappa, flagged, feedback, q, np.random.default_rng(42), settings)
    again = update_allowed_levels(kappa, flagged, feedback, q, np.random.default_rng(42), settings)
    other = update_allowed_levels(kappa, flagged, feedback, q, np.random.default_rng(43), settings)
    np.testing.assert_array_equal(first, again)
    assert (first != other).any()
    always = update_allowed_levels(kappa, flagged, feedback, q, np.random.default_rng(42), KappaUpdate(persistence=1))
    # Every state-action that moves at persistence 1 moves to the same level with probability .5.
    would_move = always != kappa
    forced = flagged & (kappa == 3) & (feedback[..., 1] < 0.95)
    optional = would_move & ~forced
    share = (first[optional] == always[optional]).mean()
    assert 0.45 < share < 0.55
    assert (first[forced] == always[forced]).all()
    assert (first[~would_move] == kappa[~would_move]).all()
