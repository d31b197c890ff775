"""Tests of the GA2M feedback profile (multicas.ga2m)."""

from __future__ import annotations

import numpy as np
import pytest

from multicas.errors import ConfigError, NotFittedError
from multicas.feedback import CountsProfile, FeedbackProfile, FeedbackTable
from multicas.ga2m import GA2MProfile, GA2MSettings

COLUMNS = ("a", "b", "c")
CARD = (3, 3, 2)


def make_table(codes: np.ndarray, level: np.ndarray, yes: np.ndarray) -> FeedbackTable:
    n = len(yes)
    return FeedbackTable(
        action="open",
        columns=COLUMNS,
        cardinality=CARD,
        codes=np.asarray(codes, dtype=np.int16),
        level=np.asarray(level, dtype=np.int8),
        yes=np.asarray(yes, dtype=bool),
        robot=np.array(["r0"] * n, dtype=object),
        operator=np.array(["op"] * n, dtype=object),
        episode=np.zeros(n, dtype=np.int64),
    )


def pair_data(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """yes with probability 0.9 when a == b, else 0.1 (no main effects: only the pair a x b matters)."""
    codes = np.column_stack([rng.integers(0, 3, n), rng.integers(0, 3, n), rng.integers(0, 2, n)])
    level = rng.integers(1, 3, n)
    p = np.where(codes[:, 0] == codes[:, 1], 0.9, 0.1)
    return codes, level, rng.random(n) < p


def test_is_a_feedback_profile() -> None:
    assert isinstance(GA2MProfile(), FeedbackProfile)


def test_learns_a_planted_pair_interaction_near_bayes() -> None:
    rng = np.random.default_rng(1)
    table = make_table(*pair_data(3000, rng))
    fresh_codes, fresh_level, fresh_yes = pair_data(20000, np.random.default_rng(2))
    # The EBM alone (no partial pooling with the contexts' own answers, which would recover any pattern
    # in contexts this well covered): its pair terms are what learns the interaction.
    profile = GA2MProfile(settings=GA2MSettings(shrinkage=0.0), seed=3).fit(table, COLUMNS)
    acc = np.mean((profile.predict_yes(fresh_codes, fresh_level) >= 0.5) == fresh_yes)
    assert acc >= 0.88  # Bayes accuracy is 0.90
    additive = GA2MProfile(settings=GA2MSettings(interactions=0, shrinkage=0.0), seed=3).fit(table, COLUMNS)
    acc_additive = np.mean((additive.predict_yes(fresh_codes, fresh_level) >= 0.5) == fresh_yes)
    assert acc_additive < 0.75  # without pairs the best additive guess is "no" everywhere (~0.63)
    pooled = GA2MProfile(settings=GA2MSettings(interactions=0), seed=3).fit(table, COLUMNS)
    acc_pooled = np.mean((pooled.predict_yes(fresh_codes, fresh_level) >= 0.5) == fresh_yes)
    assert acc_pooled >= 0.88  # the contexts' own answers correct the additive prior where they are many
    importances = profile.term_importances()
    top = max(importances, key=importances.__getitem__)
    assert top == "a & b"


def test_level_one_answers_inform_level_two() -> None:
    rng = np.random.default_rng(4)
    codes = np.column_stack([rng.integers(0, 3, 800), rng.integers(0, 3, 800), rng.integers(0, 2, 800)])
    yes = (codes[:, 0] == 0) ^ (rng.random(800) < 0.05)
    profile = GA2MProfile(seed=0).fit(make_table(codes, np.ones(800), yes), COLUMNS)  # level 1 only
    probe = np.array([[0, 1, 0], [1, 1, 0], [2, 0, 1]])
    p2 = profile.predict_yes(probe, np.full(3, 2))
    assert p2[0] > 0.8
    assert p2[1] < 0.2
    assert p2[2] < 0.2
    # The EBM is one prior for both levels and the context's level-1 answers refine it, so a level never
    # answered in a context gets the other level's posterior.
    np.testing.assert_allclose(p2, profile.predict_yes(probe, np.full(3, 1)))


def test_a_context_refused_at_level_one_is_not_trusted_at_level_two_on_the_prior_alone() -> None:
    # Everywhere else a = 0 is approved at both levels; the context (0, 2, 1) was refused at level 1 six
    # times and never supervised (the robot supervises only where it was approved). Its level-2 estimate
    # follows those refusals instead of the EBM prior, which generalises "a = 0 is approved" to it.
    rng = np.random.default_rng(11)
    codes = np.column_stack([rng.integers(0, 3, 900), rng.integers(0, 3, 900), rng.integers(0, 2, 900)])
    codes = codes[~((codes[:, 0] == 0) & (codes[:, 1] == 2) & (codes[:, 2] == 1))]
    level = rng.integers(1, 3, len(codes))
    yes = (codes[:, 0] == 0) ^ (rng.random(len(codes)) < 0.05)
    refused = np.tile([[0, 2, 1]], (6, 1))
    table = make_table(
        np.vstack([codes, refused]), np.concatenate([level, np.ones(6)]), np.concatenate([yes, np.zeros(6, bool)])
    )
    probe, approved = np.array([[0, 2, 1]]), np.array([[0, 2, 0]])
    profile = GA2MProfile(seed=0).fit(table, COLUMNS)
    assert profile.predict_yes(approved, np.array([2]))[0] > 0.8
    np.testing.assert_allclose(profile.predict_yes(probe, np.array([2])), profile.predict_yes(probe, np.array([1])))
    assert profile.predict_yes(probe, np.array([2]))[0] < 0.2  # 0.37 with the EBM alone as level 2's prior
    # With the level as the EBM's input the prior is per level: the other level's answers stay out of it.
    given = GA2MProfile(settings=GA2MSettings(level_term=True), seed=0).fit(table, COLUMNS)
    assert given.predict_yes(probe, np.array([2]))[0] > 0.5


def test_the_level_a_robot_chose_is_not_learned_as_the_humans_judgement() -> None:
    # A robot supervises (level 2) only where it was approved and asks first (level 1) where it was refused,
    # so level-2 rows are approvals because of the robot's choice. With the level as an EBM input that
    # selection becomes "the human agrees at level 2": a context never asked is then refused at level 1 and
    # approved at level 2. Blind to the level, both levels get the same prior for it.
    rng = np.random.default_rng(8)
    codes = np.column_stack([rng.integers(0, 3, 900), rng.integers(0, 3, 900), rng.integers(0, 2, 900)])
    codes = codes[~((codes[:, 0] == 2) & (codes[:, 1] == 2))]  # the context (2, 2, .) is never asked
    approve = (codes[:, 0] + codes[:, 1]) % 2 == 0
    yes = approve ^ (rng.random(len(codes)) < 0.05)
    table = make_table(codes, np.where(approve, 2, 1), yes)
    probe = np.array([[2, 2, 0], [2, 2, 1]])
    blind = GA2MProfile(seed=0).fit(table, COLUMNS)
    assert not any("level" in term for term in blind.term_importances())
    np.testing.assert_array_equal(blind.predict_yes(probe, np.full(2, 1)), blind.predict_yes(probe, np.full(2, 2)))
    assert (blind.predict_yes(probe, np.full(2, 2)) < 0.1).all()
    given = GA2MProfile(settings=GA2MSettings(level_term=True), seed=0).fit(table, COLUMNS)
    assert "level" in given.term_importances()
    assert (given.predict_yes(probe, np.full(2, 1)) < 0.1).all()
    assert (given.predict_yes(probe, np.full(2, 2)) > 0.9).all()


def test_a_profile_without_features_keeps_the_level_as_its_input() -> None:
    rng = np.random.default_rng(9)
    level = rng.integers(1, 3, 300)
    yes = (level == 1) ^ (rng.random(300) < 0.05)
    profile = GA2MProfile(seed=0).fit(make_table(np.zeros((300, 3)), level, yes), ())
    assert not profile.is_fallback
    empty = np.zeros((2, 0))
    assert profile.predict_yes(empty, np.array([1, 1]))[0] > 0.8
    assert profile.predict_yes(empty, np.array([2, 2]))[0] < 0.2


def test_levels_separate_when_the_human_answers_them_differently() -> None:
    rng = np.random.default_rng(5)
    n = 2000
    codes = np.column_stack([rng.integers(0, 3, n), rng.integers(0, 3, n), rng.integers(0, 2, n)])
    level = rng.integers(1, 3, n)
    yes = np.where(level == 1, codes[:, 0] == 0, True) ^ (rng.random(n) < 0.05)
    profile = GA2MProfile(seed=0).fit(make_table(codes, level, yes), COLUMNS)
    probe = np.array([[1, 0, 0]])
    assert profile.predict_yes(probe, np.array([1]))[0] < 0.2
    assert profile.predict_yes(probe, np.array([2]))[0] > 0.8


@pytest.mark.parametrize("n_rows", [0, 1, 5, 9])
def test_tiny_data_falls_back_without_error(n_rows: int) -> None:
    rng = np.random.default_rng(n_rows)
    codes, level, yes = pair_data(n_rows, rng)
    profile = GA2MProfile().fit(make_table(codes.reshape(n_rows, 3), level, yes), COLUMNS)
    assert profile.is_fallback
    assert profile.fit_count == 0
    p = profile.predict_yes(np.array([[0, 0, 0], [2, 1, 1]]), np.array([1, 2]))
    assert p.shape == (2,)
    assert np.all((p > 0) & (p < 1))
    if n_rows == 0:
        np.testing.assert_allclose(p, 0.5)
    assert profile.term_importances() == {}


def test_one_class_falls_back_to_smoothed_frequency() -> None:
    rng = np.random.default_rng(6)
    codes, level, _ = pair_data(200, rng)
    profile = GA2MProfile(settings=GA2MSettings(eps=0.01)).fit(make_table(codes, level, np.ones(200)), COLUMNS)
    assert profile.is_fallback
    p = profile.predict_yes(codes[:10], level[:10])
    assert np.all(p > 0.5)
    assert np.all(p <= 0.99)  # clipped to 1 - eps


def test_predict_yes_shape_range_cache_and_validation() -> None:
    rng = np.random.default_rng(7)
    table = make_table(*pair_data(600, rng))
    profile = GA2MProfile(settings=GA2MSettings(eps=0.02), seed=1)
    with pytest.raises(NotFittedError):
        profile.predict_yes(np.zeros((1, 3)), np.ones(1))
    profile.fit(table, ("a", "b"))
    assert profile.features == ("a", "b")
    codes = rng.integers(0, 3, (400, 2))
    levels = rng.integers(1, 3, 400)
    p = profile.predict_yes(codes, levels)
    assert p.shape == (400,)
    assert np.all((p >= 0.02) & (p <= 0.98))
    again = profile.predict_yes(codes[::-1], levels[::-1])  # served from the prediction cache
    np.testing.assert_array_equal(again, p[::-1])
    one_by_one = np.array([profile.predict_yes(codes[i : i + 1], levels[i : i + 1])[0] for i in range(0, 400, 37)])
    np.testing.assert_allclose(one_by_one, p[::37])
    with pytest.raises(ConfigError):
        profile.predict_yes(np.zeros((3, 3)), np.ones(3))
    with pytest.raises(ConfigError):
        GA2MProfile().fit(table, ("a", "nope"))


def test_refit_on_unchanged_data_is_cached() -> None:
    rng = np.random.default_rng(8)
    codes, level, yes = pair_data(700, rng)
    profile = GA2MProfile(seed=2)
    profile.fit(make_table(codes[:500], level[:500], yes[:500]), COLUMNS)
    first = profile.predict_yes(codes[:50], level[:50])
    assert profile.fit_count == 1
    profile.fit(make_table(codes[:500].copy(), level[:500].copy(), yes[:500].copy()), COLUMNS)
    assert profile.fit_count == 1  # same rows, a different table object: no refit
    profile.fit(make_table(codes, level, yes), COLUMNS)
    assert profile.fit_count == 2  # new rows arrived
    profile.fit(make_table(codes[:500], level[:500], yes[:500]), COLUMNS)
    assert profile.fit_count == 2  # still cached
    np.testing.assert_array_equal(profile.predict_yes(codes[:50], level[:50]), first)
    profile.fit(make_table(codes[:500], level[:500], yes[:500]), ("a", "b"))
    assert profile.fit_count == 3  # other features: a new model


def test_hyperparameter_search_runs_once_and_is_kept() -> None:
    rng = np.random.default_rng(9)
    codes, level, yes = pair_data(900, rng)
    settings = GA2MSettings(search=True, search_min_rows=400, search_grid={"interactions": (0, 3)})
    profile = GA2MProfile(settings=settings, seed=0)
    profile.fit(make_table(codes[:300], level[:300], yes[:300]), COLUMNS)
    assert profile.search_count == 0  # below the threshold
    assert profile.params is None
    profile.fit(make_table(codes[:600], level[:600], yes[:600]), COLUMNS)
    assert profile.search_count == 1
    assert profile.params is not None
    assert profile.params["interactions"] == 3  # the data need the a x b pair
    chosen = dict(profile.params)
    profile.fit(make_table(codes, level, yes), COLUMNS)
    assert profile.search_count == 1
    assert dict(profile.params) == chosen
    successor = GA2MProfile(settings=settings, params=profile.params).fit(make_table(codes, level, yes), COLUMNS)
    assert successor.search_count == 0
    assert successor.effective_params["interactions"] == 3


def test_seeded_fits_are_deterministic() -> None:
    table = make_table(*pair_data(800, np.random.default_rng(10)))
    probe = np.array([[0, 0, 0], [0, 1, 1], [2, 2, 0]])
    p1 = GA2MProfile(seed=5).fit(table, COLUMNS).predict_yes(probe, np.array([1, 2, 1]))
    p2 = GA2MProfile(seed=5).fit(table, COLUMNS).predict_yes(probe, np.array([1, 2, 1]))
    np.testing.assert_array_equal(p1, p2)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"interactions": -1},
        {"learning_rate": 0.0},
        {"max_rounds": 0},
        {"smoothing_rounds": -1},
        {"smoothing_rounds": True},
        {"eps": 0.5},
        {"n_jobs": 0},
        {"search_grid": {"bogus": (1, 2)}},
        {"search_grid": {"interactions": ()}},
        {"search_folds": 1},
        {"level_term": "yes"},
    ],
)
def test_settings_are_validated(kwargs: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        GA2MSettings(**kwargs)


def test_the_smoothing_rounds_reach_the_ebm_for_main_and_pair_terms() -> None:
    table = make_table(*pair_data(300, np.random.default_rng(3)))
    profile = GA2MProfile(settings=GA2MSettings(smoothing_rounds=7), seed=1).fit(table, COLUMNS)
    model = profile._current.model if profile._current is not None else None
    assert model is not None
    assert model.smoothing_rounds == 7
    assert model.interaction_smoothing_rounds == 7
    assert GA2MSettings().ebm_params()["smoothing_rounds"] == 0


def test_params_are_validated() -> None:
    with pytest.raises(ConfigError):
        GA2MProfile(params={"random_state": 3})


def _rare_context_table() -> FeedbackTable:
    """400 answers in contexts a in {0, 1} (a = 0 approved, a = 1 refused), and 3 approvals in context a = 2."""
    rng = np.random.default_rng(8)
    common = np.column_stack([rng.integers(0, 2, 400), rng.integers(0, 3, 400), rng.integers(0, 2, 400)])
    rare = np.array([[2, 0, 0]] * 3)
    codes = np.vstack([common, rare])
    yes = np.concatenate([common[:, 0] == 0, np.ones(3, dtype=bool)])
    return make_table(codes, np.ones(len(yes)), yes)


def test_a_context_seen_a_few_times_is_not_certain_and_an_unseen_one_is_a_coin() -> None:
    table = _rare_context_table()
    shrunk = GA2MProfile(seed=0).fit(table, COLUMNS)
    raw = GA2MProfile(settings=GA2MSettings(shrinkage=0.0), seed=0).fit(table, COLUMNS)
    seen_thrice, unseen = np.array([[2, 0, 0]]), np.array([[2, 2, 1]])
    ones = np.ones(1)
    # Three approvals of a value seen only there: the raw EBM says 0.999; the posterior stays below the
    # 0.95 gate for level 3. A context with that value never seen as a combination follows those three
    # approvals no further than a uniform prior with three approvals would (0.8), and is not certain.
    assert raw.predict_yes(seen_thrice, ones)[0] > 0.99
    assert 0.6 < shrunk.predict_yes(seen_thrice, ones)[0] < 0.95
    assert 0.5 < shrunk.predict_yes(unseen, ones)[0] < 0.85
    # Where the data are plentiful the EBM speaks: contexts seen ~70 times follow it closely.
    common = np.array([[0, 1, 0], [1, 1, 0]])
    np.testing.assert_allclose(shrunk.predict_yes(common, np.ones(2)), raw.predict_yes(common, np.ones(2)), atol=0.06)
    assert shrunk.predict_yes(common, np.ones(2))[0] > 0.9
    assert shrunk.predict_yes(common, np.ones(2))[1] < 0.1


def test_shrinkage_must_be_non_negative() -> None:
    with pytest.raises(ConfigError, match="shrinkage"):
        GA2MSettings(shrinkage=-1.0)


def test_a_little_more_data_refreshes_the_counts_and_keeps_the_ebm() -> None:
    rng = np.random.default_rng(9)
    codes, level, yes = pair_data(700, rng)
    profile = GA2MProfile(seed=2)  # refit_growth 0.25: the EBM is refitted from 625 rows on
    profile.fit(make_table(codes[:500], level[:500], yes[:500]), COLUMNS)
    # 50 more rows, all "no" in one context: the EBM stays, the counts it is shrunk toward move.
    extra = np.tile(codes[:1], (50, 1))
    grown = make_table(
        np.vstack([codes[:500], extra]),
        np.concatenate([level[:500], np.ones(50)]),
        np.concatenate([yes[:500], np.zeros(50, dtype=bool)]),
    )
    before = profile.predict_yes(codes[:1], np.ones(1))[0]
    profile.fit(grown, COLUMNS)
    assert profile.fit_count == 1
    after = profile.predict_yes(codes[:1], np.ones(1))[0]
    assert abs(after - before) > 1e-3  # the counts moved the prediction without an EBM refit
    profile.fit(make_table(codes, level, yes), COLUMNS)  # not an extension of the last rows: refit
    assert profile.fit_count == 2
    unchanged = GA2MProfile(settings=GA2MSettings(refit_growth=0.0), seed=2)
    unchanged.fit(make_table(codes[:500], level[:500], yes[:500]), COLUMNS)
    unchanged.fit(grown, COLUMNS)
    assert unchanged.fit_count == 2  # refit_growth 0 refits on every change


def test_an_unseen_combination_of_well_known_values_follows_the_additive_model() -> None:
    """Partial pooling: a context never seen as a whole inherits what its values say elsewhere."""
    rng = np.random.default_rng(9)
    codes = np.column_stack([rng.integers(0, 3, 600), rng.integers(0, 3, 600), rng.integers(0, 2, 600)])
    keep = ~((codes[:, 0] == 0) & (codes[:, 1] == 2))  # the combination a = 0, b = 2 is never asked
    codes = codes[keep]
    yes = (codes[:, 0] == 0) ^ (rng.random(len(codes)) < 0.05)  # the human approves a = 0, whatever b
    profile = GA2MProfile(seed=0).fit(make_table(codes, np.ones(len(codes)), yes), COLUMNS)
    unseen = np.array([[0, 2, 0], [1, 2, 0]])
    p = profile.predict_yes(unseen, np.ones(2))
    assert p[0] > 0.85  # a = 0 is approved everywhere it was seen
    assert p[1] < 0.15
    counts = CountsProfile().fit(make_table(codes, np.ones(len(codes)), yes), COLUMNS)
    np.testing.assert_allclose(counts.predict_yes(unseen[:1], np.ones(1)), 0.5)  # counts cannot generalise
