"""The GA2M feedback profile lambda: InterpretML's Explainable Boosting Machine with pairwise terms.

:class:`GA2MProfile` implements :class:`multicas.feedback.FeedbackProfile`: one binary model per obstacle
action that predicts P(yes | active features, level), "yes" being approve at level 1 / no override at
level 2: an EBM over the features, blind to the level the robot chose to ask at, is the prior of every
context's Beta posterior at each level (see :class:`GA2MProfile` for why). Every input is nominal (the
integer codes of :class:`~multicas.feedback.FeedbackTable`), so EBM bins are exactly the categories.

Costs are kept small because the profile is refitted during a run: fast EBM settings
(one outer bag, one worker, no smoothing rounds, 50 rounds at learning rate 0.2 with early stopping: on the
feedback of a run as accurate on held-out answers as 300 rounds at 0.05 with EBM's 75 smoothing rounds, and
three times faster; ``benchmarks/learning.py`` measures both), a fit cache keyed on
(features, number of rows, a digest of the rows, hyperparameters) so refitting on unchanged data is free,
an optional one-off hyperparameter search (the paper grid-searched its GAM) whose result is kept for every
later refit, and a prediction cache per fitted model so the ~200 states x 2 levels asked at every replan
cost a few array operations.

With too little data (fewer than ``min_rows`` rows, or one class only) the profile falls back to the
Dirichlet counts of :class:`~multicas.feedback.CountsProfile` (0.5 with no data), without error; with data,
the EBM's prediction for a context is shrunk toward those counts until the context has enough answers
(:attr:`GA2MSettings.shrinkage`), so a handful of answers never looks like certainty.
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from multicas.errors import ConfigError, NotFittedError
from multicas.feedback import CountsProfile, FeedbackTable
from multicas.ga2m_settings import TUNABLE, GA2MSettings

logger = logging.getLogger(__name__)


@dataclass(eq=False)
class _Fitted:
    """One fitted model (an EBM, or None for the counts fallback), the counts it shrinks toward, a cache.

    ``rows`` and ``digest`` identify the rows the EBM was fitted on (the counts may be newer).
    """

    model: Any | None
    counts: CountsProfile
    rows: int = 0
    digest: str = ""
    features: tuple[str, ...] = ()
    pred_keys: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int64))
    pred_vals: np.ndarray = field(default_factory=lambda: np.empty(0))
    #: Rows per value of each feature (all levels): the EBM's evidence for that value.
    support: tuple[np.ndarray, ...] = ()


def _support(codes: np.ndarray, cardinality: Sequence[int]) -> tuple[np.ndarray, ...]:
    """Rows per value of each feature column of ``codes``."""
    return tuple(np.bincount(codes[:, j], minlength=c).astype(float) for j, c in enumerate(cardinality))


def _digest(codes: np.ndarray, level: np.ndarray, yes: np.ndarray) -> str:
    """A digest of the rows a model is fitted on."""
    return hashlib.blake2b(codes.tobytes() + level.tobytes() + yes.tobytes(), digest_size=16).hexdigest()


def _ebm_class() -> Any:
    """The EBM classifier class (imported lazily: importing interpret takes about a second)."""
    from interpret.glassbox import ExplainableBoostingClassifier

    return ExplainableBoostingClassifier


@dataclass(eq=False)
class GA2MProfile:
    """lambda for one obstacle action as a GA2M: an EBM over the nominal features, with pairs, as the prior
    of each context's answers at each level.

    **Why one binary model per obstacle action, over both levels.** The signals at level 1 (approve /
    disapprove) and level 2 (none / override) are disjoint, so a four-class model over the signals would
    spend capacity on a split that is always known (the level decides which pair is possible) and would
    couple two binary questions through one softmax. One model per level cannot use the level-1 answers,
    which come first while kappa is still {0, 1}, for the level-2 estimate that decides whether level 3
    may be unlocked. So one binary model "yes" (approve / no override) is fitted on the answers of both
    levels.

    **Why the level is not an input of the EBM** (:attr:`GA2MSettings.level_term` puts it back). The level
    a robot asks at is its own choice, made from its estimate: it supervises (level 2) only where level 1
    was approved, and asks first or hands over where it was refused. Given the level, a model learns that
    selection: level-2 rows are nearly all approvals, so a level main term says "at level 2 the human
    agrees", and a busy crosswalk refused three times at level 1, never tried at level 2, was predicted
    0.4-0.6 at level 2 (the paper's human; blind to the level, the default reproduction study gained 1-3
    points of obstacle level-optimality, see the README). Without the level, the EBM learns the human's
    judgement of a context from every answer, and it is the prior of both levels. A context's answers at
    one level then refine that shared prior for the other: a context refused three times at level 1 and
    never supervised is no longer judged at level 2 by the EBM alone, which generalises from other contexts
    that share its feature values, but by those refusals too (with the tie rule of
    :func:`~multicas.discovery.checks.undecided_tie` that waits on a tie answers can still break, the
    default reproduction's obstacle level-optimality on the large campus rose from 93.8 to 95.5%, see the
    README). The Beta posterior of each context and
    level (see :attr:`GA2MSettings.shrinkage`) still separates the levels wherever the human answers them
    differently, after a few answers at each: the other level's answers move the prior, the level's own
    answers outweigh a prior of strength ``s`` once they are more than ``s``. A profile with no feature at
    all keeps the level as its one input (and a per-level prior).

    Args (dataclass fields):
        settings: fit settings (:class:`GA2MSettings`).
        seed: the EBM ``random_state`` and the seed of the search's folds.
        params: hyperparameters chosen elsewhere (e.g. by another profile's search), reused as is;
            their presence also skips this profile's own search.

    Hyperparameters chosen by a search are kept for every later fit (see :attr:`params`), so a
    factory for discovery candidates can pass ``params=current.params`` on to new profiles.
    """

    settings: GA2MSettings = field(default_factory=GA2MSettings)
    seed: int = 0
    params: Mapping[str, Any] | None = None
    features: tuple[str, ...] = ()
    fit_count: int = 0
    search_count: int = 0
    _cardinality: tuple[int, ...] = ()
    _current: _Fitted | None = None
    _cache: OrderedDict[tuple[Any, ...], _Fitted] = field(default_factory=OrderedDict)

    def __post_init__(self) -> None:
        if self.params is not None:
            unknown = sorted(set(self.params) - TUNABLE)
            if unknown:
                raise ConfigError(f"GA2MProfile.params: {unknown[0]!r} is not a tunable EBM argument")
            self.params = MappingProxyType(dict(self.params))

    # -- fitting -------------------------------------------------------------------------------------

    @property
    def effective_params(self) -> dict[str, Any]:
        """The EBM hyperparameters the next fit uses (settings, overridden by :attr:`params`)."""
        out = self.settings.ebm_params()
        if self.params is not None:
            out.update(self.params)
        return out

    @property
    def is_fallback(self) -> bool:
        """True when the last fit used the counts fallback (too little data, or one class only)."""
        if self._current is None:
            raise NotFittedError("GA2MProfile.is_fallback read before fit")
        return self._current.model is None

    def fit(self, table: FeedbackTable, features: Sequence[str]) -> GA2MProfile:
        """Learn P(yes | features, level) from ``table``; a fit on data seen before is reused.

        Raises:
            ConfigError: if a feature is not a column of ``table``.
        """
        features = tuple(features)
        missing = [f for f in features if f not in table.columns]
        if missing:
            raise ConfigError(
                f"GA2MProfile.fit: {missing[0]!r} is not a feedback column of "
                f"{table.action!r} (columns: {', '.join(table.columns)})"
            )
        idx = table.column_indices(features)
        codes = np.ascontiguousarray(table.codes[:, idx], dtype=np.int16)
        level = np.ascontiguousarray(table.level, dtype=np.int8)
        yes = np.ascontiguousarray(table.yes, dtype=bool)
        self.features = features
        self._cardinality = tuple(table.cardinality[i] for i in idx)
        n_rows = len(yes)
        n_yes = int(yes.sum())
        usable = n_rows >= self.settings.min_rows and 0 < n_yes < n_rows
        if usable and self.settings.search and self.params is None and n_rows >= self.settings.search_min_rows:
            self._search(codes, level, yes)
        params = self.effective_params
        counts = CountsProfile(prior_strength=self.settings.prior_strength).fit(table, features)
        current = self._current
        if usable and current is not None and current.model is not None and self._grown(current, codes, level, yes):
            # The data only grew a little since the EBM was fitted: keep it, shrink it toward fresh counts.
            self._current = _Fitted(
                model=current.model,
                counts=counts,
                rows=current.rows,
                digest=current.digest,
                features=current.features,
                pred_keys=current.pred_keys,
                pred_vals=current.pred_vals,
                support=_support(codes, self._cardinality),
            )
            return self
        digest = _digest(codes, level, yes)
        key = (features, n_rows, digest, tuple(sorted((k, repr(v)) for k, v in params.items())), usable)
        cached = self._cache.get(key)
        if cached is not None:
            self._cache.move_to_end(key)
            self._current = cached
            return self
        if usable:
            model = self._fit_ebm(codes, level, yes, params)
            fitted = _Fitted(
                model=model,
                counts=counts,
                rows=n_rows,
                digest=digest,
                features=features,
                support=_support(codes, self._cardinality),
            )
        else:
            fitted = _Fitted(model=None, counts=counts)
            logger.debug("GA2MProfile(%s): %d rows, %d yes: counts fallback", table.action, n_rows, n_yes)
        self._cache[key] = fitted
        while len(self._cache) > self.settings.cache_size:
            self._cache.popitem(last=False)
        self._current = fitted
        return self

    def _grown(self, current: _Fitted, codes: np.ndarray, level: np.ndarray, yes: np.ndarray) -> bool:
        """Whether the rows extend those ``current``'s EBM was fitted on by less than ``refit_growth``."""
        n_rows, old = len(yes), current.rows
        growth = self.settings.refit_growth
        if growth <= 0 or current.features != self.features or not old <= n_rows < old * (1.0 + growth):
            return False
        return _digest(codes[:old], level[:old], yes[:old]) == current.digest

    @property
    def _level_input(self) -> bool:
        """Whether the EBM takes the level as an input (see the class docstring)."""
        return self.settings.level_term or not self.features

    def _design(self, codes: np.ndarray, level: np.ndarray) -> np.ndarray:
        if not self._level_input:
            return codes.astype(np.int64)
        return np.column_stack([codes.astype(np.int64), level.astype(np.int64)])

    def _names(self) -> list[str]:
        if not self._level_input:
            return list(self.features)
        level_name = "level"
        while level_name in self.features:
            level_name += "_"
        return [*self.features, level_name]

    def _new_ebm(self, params: Mapping[str, Any]) -> Any:
        return _ebm_class()(
            feature_names=self._names(),
            feature_types=["nominal"] * len(self._names()),
            n_jobs=self.settings.n_jobs,
            random_state=self.seed,
            **params,
        )

    def _fit_ebm(self, codes: np.ndarray, level: np.ndarray, yes: np.ndarray, params: Mapping[str, Any]) -> Any:
        model = self._new_ebm(params)
        model.fit(self._design(codes, level), yes)
        self.fit_count += 1
        return model

    def _search(self, codes: np.ndarray, level: np.ndarray, yes: np.ndarray) -> None:
        """Choose hyperparameters once by a stratified, seeded grid search (scored by log loss)."""
        folds = self.settings.search_folds
        minority = int(min(yes.sum(), len(yes) - yes.sum()))
        if minority < 2 * folds:
            logger.debug("GA2MProfile: search deferred, only %d rows of the rarer answer", minority)
            return
        from sklearn.model_selection import GridSearchCV, StratifiedKFold

        grid = {k: list(v) for k, v in self.settings.search_grid.items()}
        search = GridSearchCV(
            self._new_ebm(self.settings.ebm_params()),
            grid,
            scoring="neg_log_loss",
            cv=StratifiedKFold(n_splits=folds, shuffle=True, random_state=self.seed),
            refit=False,
            error_score="raise",
            n_jobs=1,
        )
        search.fit(self._design(codes, level), yes)
        self.search_count += 1
        self.params = MappingProxyType(dict(search.best_params_))
        logger.info("GA2MProfile: hyperparameters chosen on %d rows: %s", len(yes), dict(self.params))

    # -- prediction ----------------------------------------------------------------------------------

    def _keys(self, codes: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """One integer per (codes, level) row (per codes row where the EBM ignores the level); codes outside a
        column's range count as unknown (-1)."""
        key = np.zeros(len(levels), dtype=np.int64)
        for j, card in enumerate(self._cardinality):
            col = codes[:, j].astype(np.int64)
            col = np.where((col < -1) | (col >= card), -1, col)
            key = key * (card + 1) + (col + 1)
        if not self._level_input:
            return key
        lvl = np.asarray(levels, dtype=np.int64)
        return key * 3 + np.clip(lvl, 0, 2)

    def predict_yes(self, codes: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """P(yes) for rows of codes over :attr:`features` at ``levels``, clipped to [eps, 1 - eps].

        The EBM's prediction is shrunk toward the counts posterior of the row's context (see
        :attr:`GA2MSettings.shrinkage`). Vectorised: distinct (codes, level) rows go through the EBM once
        per fitted model (cached).

        Raises:
            NotFittedError: before :meth:`fit`.
            ConfigError: if the shapes do not match :attr:`features`.
        """
        fitted = self._current
        if fitted is None:
            raise NotFittedError("GA2MProfile.predict_yes called before fit")
        codes = np.asarray(codes)
        levels = np.asarray(levels)
        if codes.ndim != 2 or codes.shape[1] != len(self.features) or levels.shape != (codes.shape[0],):
            raise ConfigError(
                f"GA2MProfile.predict_yes: expected codes (n, {len(self.features)}) and levels "
                f"(n,), got {codes.shape} and {levels.shape}"
            )
        eps = self.settings.eps
        model = fitted.model
        if model is None:
            return np.clip(fitted.counts.predict_yes(codes, levels), eps, 1.0 - eps)
        learned = self._predict_ebm(fitted, model, codes, levels)
        shrink = self.settings.shrinkage
        if shrink > 0:
            learned = self._posterior(fitted, learned, codes, levels)
        return np.clip(learned, eps, 1.0 - eps)

    def _posterior(self, fitted: _Fitted, learned: np.ndarray, codes: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """The context's Beta posterior mean with the EBM as its prior (see :attr:`GA2MSettings.shrinkage`);
        blind to the level, the EBM is one prior for both levels, first updated with the context's answers at
        the other level (with the same strength), then with its answers at the level asked."""
        s, clip = self.settings.shrinkage, self.settings.prior_clip
        prior = np.clip(learned, clip, 1.0 - clip)
        if fitted.support:
            support = np.min([sup[codes[:, j]] for j, sup in enumerate(fitted.support)], axis=0)
            prior = (support * prior + s * 0.5) / (support + s)
        stats = fitted.counts.context_stats(codes)
        rows, lvl = np.arange(len(stats)), np.asarray(levels, dtype=np.int64)
        if not self._level_input:  # one prior for both levels: the context's answers at the other level refine it
            other = stats[rows, 3 - lvl]
            prior = (other[:, 1] + s * prior) / (other[:, 0] + s)
        mine = stats[rows, lvl]
        return (mine[:, 1] + s * prior) / (mine[:, 0] + s)

    def _predict_ebm(self, fitted: _Fitted, model: Any, codes: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """The EBM's P(yes) per row; distinct (codes, level) rows are predicted once and cached per fit."""
        keys = self._keys(codes, levels)
        uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        pos = np.clip(np.searchsorted(fitted.pred_keys, uniq), 0, max(len(fitted.pred_keys) - 1, 0))
        known = (fitted.pred_keys[pos] == uniq) if len(fitted.pred_keys) else np.zeros(len(uniq), dtype=bool)
        if not known.all():
            new = ~known
            rows = first[new]
            proba = model.predict_proba(self._design(codes[rows], levels[rows]))
            yes_col = [bool(c) for c in model.classes_].index(True)
            all_keys = np.concatenate([fitted.pred_keys, uniq[new]])
            all_vals = np.concatenate([fitted.pred_vals, proba[:, yes_col]])
            order = np.argsort(all_keys, kind="stable")
            fitted.pred_keys, fitted.pred_vals = all_keys[order], all_vals[order]
            pos = np.searchsorted(fitted.pred_keys, uniq)
        return fitted.pred_vals[pos][inverse]

    def term_importances(self) -> dict[str, float]:
        """EBM term importances (mean |score|) by term name; empty for the counts fallback.

        Raises:
            NotFittedError: before :meth:`fit`.
        """
        if self._current is None:
            raise NotFittedError("GA2MProfile.term_importances called before fit")
        model = self._current.model
        if model is None:
            return {}
        return {str(n): float(v) for n, v in zip(model.term_names_, model.term_importances(), strict=True)}
