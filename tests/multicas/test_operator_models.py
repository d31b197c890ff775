"""Tests of the operator models (multicas.operator_models, multicas.mixture) and of discovery within groups of
operators (multicas.discovery.groups), on synthetic door feedback of the tiny campus."""

from __future__ import annotations

import numpy as np
import pytest
from operator_helpers import door_log

from multicas.campus import Campus
from multicas.discovery import DiscoverySettings, indiscriminate_states
from multicas.discovery.groups import grouped_discover, operator_groups
from multicas.domain import build_domain
from multicas.errors import ConfigError
from multicas.feedback import CountsProfile
from multicas.mixture import MixtureSettings, _em, cell_counts, fit_mixture, pooled_rate, select_types
from multicas.operator_models import OperatorProfile, predict_by_operator, wrap_factory

ACTIVE = ("region", "state")
SETTINGS = DiscoverySettings(k=3)
#: Codes over (region, state) of the two closed doors of the tiny campus: b1 and b2.
B1, B2 = np.array([[0, 0]]), np.array([[1, 0]])


def opposite(campus: Campus, n: int = 600, seed: int = 0):  # type: ignore[no-untyped-def]
    return door_log(campus, {"a": lambda f: f["region"] == "b1", "b": lambda f: f["region"] == "b2"}, n, seed)


@pytest.mark.parametrize("model", ["per-operator", "mixture"])
def test_opposite_rules_on_an_active_feature_add_no_feature_and_each_operator_is_predicted(
    tiny_campus: Campus, model: str
) -> None:
    log = opposite(tiny_campus)
    table = log.table("open")
    domain = build_domain(tiny_campus)
    # Pooled, every door context looks indiscriminate: the disagreement is real.
    pooled = CountsProfile().fit(table, ACTIVE)
    assert indiscriminate_states(domain, {"open": pooled}, {"open": table}, SETTINGS)
    for seed in range(5):
        result = grouped_discover({"open": table}, domain, CountsProfile, np.random.default_rng(seed), SETTINGS, model)
        assert not result.accepted, result.reason
    profile = OperatorProfile(base=CountsProfile(), model=model).fit(table, ACTIVE)
    level = np.array([1])
    assert profile.predict_operator(B1, level, ["a"])[0] > 0.85
    assert profile.predict_operator(B1, level, ["b"])[0] < 0.15
    assert profile.predict_operator(B2, level, ["a"])[0] < 0.15
    assert profile.predict_operator(B2, level, ["b"])[0] > 0.85
    # Planning uses the expected answer under who answered (about half each here).
    assert 0.35 < profile.predict_yes(B1, level)[0] < 0.65
    right = (predict_by_operator(profile, table, slice(None)) >= 0.5) == table.yes
    assert right.mean() > 0.9


@pytest.mark.parametrize("model", ["per-operator", "mixture"])
def test_a_hidden_feature_one_operator_uses_is_found_and_attributed_to_that_operator(
    tiny_campus: Campus, model: str
) -> None:
    log = door_log(tiny_campus, {"a": lambda f: f["time_of_day"] == "morning", "b": lambda f: True}, 800, seed=1)
    table = log.table("open")
    domain = build_domain(tiny_campus)
    accepted = []
    for seed in range(3):
        result = grouped_discover({"open": table}, domain, CountsProfile, np.random.default_rng(seed), SETTINGS, model)
        if result.accepted:
            accepted.append(result)
    assert accepted
    for result in accepted:
        assert result.features == ("time_of_day",)
        members = [part.split("=")[-1].split("+") for part in result.explains]
        assert members == [["a"]], result.explains


def test_the_mixture_collapses_identical_operators_to_one_type(tiny_campus: Campus) -> None:
    same = {f"op{i}": (lambda f: f["region"] == "b1" or f["time_of_day"] == "morning") for i in range(4)}
    table = door_log(tiny_campus, same, 1200, seed=2).table("open")
    profile = OperatorProfile(base=CountsProfile(), model="mixture").fit(table, ACTIVE)
    assert profile.types is not None
    assert profile.types.k == 1
    pooled = CountsProfile().fit(table, ACTIVE)
    levels = np.array([1, 2, 1, 2])
    codes = np.array([[0, 0], [0, 0], [1, 0], [1, 0]])
    np.testing.assert_allclose(profile.predict_yes(codes, levels), pooled.predict_yes(codes, levels))
    assert operator_groups(table, ACTIVE, "mixture") == [("t0", ("op0", "op1", "op2", "op3"))]


def test_the_mixture_recovers_two_types_of_operators(tiny_campus: Campus) -> None:
    rules = {f"x{i}": (lambda f: f["region"] == "b1") for i in range(4)}
    rules |= {f"y{i}": (lambda f: f["time_of_day"] == "morning") for i in range(4)}
    table = door_log(tiny_campus, rules, 1600, seed=3).table("open")
    profile = OperatorProfile(base=CountsProfile(), model="mixture").fit(table, ACTIVE)
    types = profile.operator_types()
    assert profile.types is not None
    assert profile.types.k == 2
    assert len({types[f"x{i}"] for i in range(4)}) == 1
    assert len({types[f"y{i}"] for i in range(4)}) == 1
    assert types["x0"] != types["y0"]
    assert profile.types.membership.max(axis=1).min() > 0.9


def test_an_operator_seen_a_few_times_borrows_strength_from_the_pool(tiny_campus: Campus) -> None:
    rules = {"a": lambda f: True, "b": lambda f: True, "rare": lambda f: False}
    table = door_log(tiny_campus, rules, 400, seed=4, noise=0.0, shares=[0.495, 0.495, 0.01]).table("open")
    rare = int((table.operator == "rare").sum())
    assert 1 <= rare <= 10
    pooled = CountsProfile().fit(table, ACTIVE)
    for model in ("per-operator", "mixture"):
        profile = OperatorProfile(base=CountsProfile(), model=model).fit(table, ACTIVE)
        for codes in (B1, B2):
            p_pool = pooled.predict_yes(codes, np.array([1]))[0]
            p_rare = profile.predict_operator(codes, np.array([1]), ["rare"])[0]
            # Its own answers (all "no") pull it down, the pool holds it up: neither 0 nor 1.
            assert 0.05 < p_rare <= p_pool + 1e-9, (model, p_rare, p_pool)


def test_select_types_is_deterministic_and_counts_aggregate() -> None:
    rng = np.random.default_rng(0)
    operator = rng.integers(6, size=3000)
    cell = rng.integers(20, size=3000)
    rule = np.where(operator < 3, cell % 2 == 0, cell % 2 == 1)
    yes = np.where(rng.random(3000) < 0.05, rng.random(3000) < 0.5, rule)
    n, y = cell_counts(operator, cell, yes, 6, 20)
    assert n.sum() == 3000
    assert y.sum() == yes.sum()
    first = select_types(operator, cell, yes, 6, 20)
    second = select_types(operator, cell, yes, 6, 20)
    assert first.k == 2
    np.testing.assert_array_equal(first.labels(), second.labels())
    np.testing.assert_array_equal(first.labels(), [0, 0, 0, 1, 1, 1])
    one = fit_mixture(n, y, 1, pooled_rate(n, y))
    assert one.k == 1
    np.testing.assert_allclose(one.membership, 1.0)


def _em_reference(n: np.ndarray, y: np.ndarray, r: np.ndarray, prior: np.ndarray, settings: MixtureSettings) -> tuple:
    """EM written with whole-array numpy, as the module docstring states it (the compiled loop must agree)."""
    s, previous, loglik = settings.prior_strength, -np.inf, -np.inf
    for _ in range(settings.max_iter):
        theta = np.clip((r.T @ y + s * prior) / (r.T @ n + s), 1e-6, 1 - 1e-6)
        weights = (r.sum(axis=0) + 1e-3) / (r.shape[0] + 1e-3 * r.shape[1])
        joint = y @ np.log(theta).T + (n - y) @ np.log1p(-theta).T + np.log(weights)
        norm = np.logaddexp.reduce(joint, axis=1)
        r = np.exp(joint - norm[:, None])
        loglik = float(norm.sum())
        if loglik - previous < settings.tol * (1.0 + abs(loglik)):
            break
        previous = loglik
    return r, loglik


@pytest.mark.parametrize("k", [1, 2, 3])
def test_the_compiled_em_loop_agrees_with_whole_array_numpy(k: int) -> None:
    rng = np.random.default_rng(k)
    n = rng.integers(0, 6, size=(7, 30)).astype(float)
    n[rng.random(n.shape) < 0.4] = 0.0  # most operators answer in a few cells only
    y = np.floor(n * rng.random(n.shape))
    prior = pooled_rate(n, y)
    start = rng.dirichlet(np.ones(k), size=7)
    settings = MixtureSettings()
    fitted = _em(n, y, start.copy(), prior, settings)
    membership, loglik = _em_reference(n, y, start.copy(), prior, settings)
    np.testing.assert_allclose(fitted.membership, membership, rtol=1e-9, atol=1e-12)
    assert fitted.loglik == pytest.approx(loglik, rel=1e-12)
    np.testing.assert_allclose(fitted.membership.sum(axis=1), 1.0)


def test_bad_settings_and_models_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="max_types"):
        MixtureSettings(max_types=0)
    with pytest.raises(ConfigError, match="operator model"):
        wrap_factory(CountsProfile, "everyone")
    with pytest.raises(ConfigError, match="per-operator or mixture"):
        OperatorProfile(base=CountsProfile(), model="pooled")
