"""The fit settings of the GA2M feedback profile (:class:`multicas.ga2m.GA2MProfile`), validated on creation."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from multicas.errors import ConfigError

#: EBM constructor arguments a search grid or a ``params`` override may set.
TUNABLE: frozenset[str] = frozenset(
    {
        "interactions",
        "learning_rate",
        "max_rounds",
        "early_stopping_rounds",
        "early_stopping_tolerance",
        "max_leaves",
        "min_samples_leaf",
        "smoothing_rounds",
        "interaction_smoothing_rounds",
        "greedy_ratio",
        "inner_bags",
        "outer_bags",
        "validation_size",
        "max_interaction_bins",
    }
)

_DEFAULT_GRID: Mapping[str, tuple[Any, ...]] = MappingProxyType({"interactions": (0, 3), "learning_rate": (0.1, 0.2)})


@dataclass(frozen=True, slots=True, kw_only=True)
class GA2MSettings:
    """How :class:`GA2MProfile` fits its EBM.

    Attributes:
        interactions: pairwise terms (an int, or a string such as ``"3x"`` = 3 x number of inputs).
        learning_rate, max_rounds, early_stopping_rounds: the boosting budget (fast defaults; stopping after 5
            rounds without a gain on EBM's validation rows is as accurate on held-out answers as after 20,
            with a third fewer boosting steps: ``benchmarks/learning.py`` measures both).
        smoothing_rounds: EBM's initial rounds of random (smoothing) splits, for the main and the pair terms
            alike; every input is nominal, where smoothing buys nothing, so 0.
        outer_bags: EBM outer bags (1 = fast; EBM's default is 14).
        n_jobs: EBM workers (1 keeps fits predictable on the 2-core CI machine).
        min_rows: below this many rows the counts fallback is used.
        eps: predictions are clipped to ``[eps, 1 - eps]``.
        prior_strength: Dirichlet prior of the counts fallback (and of the counts the EBM shrinks toward).
        shrinkage: the strength ``s`` (in answers) of the EBM as the prior of each context: the prediction
            for a context and level with ``n`` answers, ``y`` of them yes, is the Beta posterior mean
            ``(y + s * m) / (n + s)`` with prior mean ``m`` = the EBM's prediction, clipped to
            ``[prior_clip, 1 - prior_clip]`` and pulled toward 0.5 where the EBM has little evidence for the
            context's feature values: ``m = (k * EBM + s * 0.5) / (k + s)``, ``k`` = the rows of the rarest
            of the context's values (the uniform prior of the counts, with the same strength, for a value the
            EBM has next to no rows of). So a context seen a few
            times is never certain (a raw boosted model gave P = 0.999 after 2-5 answers), a context's own
            answers take over once it has many, and a context never seen *as a combination* inherits what
            the additive model learned from its values elsewhere (a small push door in an unvisited
            building is predicted from small doors and push doors seen in the others), while a context
            with a value hardly seen stays near a coin: partial pooling with the GA2M as the shared level.
            The default strength, 2, is the counts prior's, so the credible bounds of
            :mod:`multicas.exploration` (Beta with strength answers + 2 around this mean) are this
            posterior's. 0 turns it off (the raw EBM). Without ``level_term`` the EBM is the prior of both
            levels and the context's answers at the other level update it first: ``m`` becomes
            ``(y' + s * m) / (n' + s)`` for ``n'`` answers at the other level, ``y'`` of them yes.
        prior_clip: how certain the EBM may be as a prior (see ``shrinkage``).
        level_term: give the EBM the level as an input (a level main term and level x feature pairs). Off by
            default: the level a robot asks at is chosen from its own estimate (level 2 only where level 1
            was approved), so a level term learns that selection, not the human (see
            :class:`~multicas.ga2m.GA2MProfile`); each context's own answers still separate the levels.
        refit_growth: a refit on the same rows plus fewer than this share of new ones (same features) keeps
            the EBM and refreshes only the counts it is shrunk toward, so a profile refitted after every
            episode fits its EBM about log(n) / log(1 + refit_growth) times instead of n times; 0 refits
            every time.
        search: run a one-off hyperparameter search once the data reach ``search_min_rows`` rows.
        search_min_rows: the data size that triggers the search.
        search_grid: EBM argument -> values to try (keys from :data:`TUNABLE`).
        search_folds: cross-validation folds of the search (stratified, seeded).
        cache_size: fitted models kept (least recently used dropped first).
    """

    interactions: int | str = 3
    learning_rate: float = 0.2
    max_rounds: int = 50
    early_stopping_rounds: int = 5
    smoothing_rounds: int = 0
    outer_bags: int = 1
    n_jobs: int = 1
    min_rows: int = 10
    eps: float = 1e-3
    prior_strength: float = 2.0
    shrinkage: float = 2.0
    prior_clip: float = 0.02
    level_term: bool = False
    refit_growth: float = 0.25
    search: bool = False
    search_min_rows: int = 200
    search_grid: Mapping[str, tuple[Any, ...]] = field(default_factory=lambda: _DEFAULT_GRID)
    search_folds: int = 3
    cache_size: int = 4

    def __post_init__(self) -> None:
        if isinstance(self.interactions, bool) or not isinstance(self.interactions, int | str):
            raise ConfigError(
                f"GA2MSettings.interactions: expected an int or a string like '3x', got {self.interactions!r}"
            )
        if isinstance(self.interactions, int) and self.interactions < 0:
            raise ConfigError("GA2MSettings.interactions: must be >= 0")
        if not 0.0 < self.learning_rate <= 1.0:
            raise ConfigError(f"GA2MSettings.learning_rate: must lie in (0, 1], got {self.learning_rate!r}")
        for name in ("max_rounds", "early_stopping_rounds", "outer_bags", "min_rows", "search_min_rows", "cache_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"GA2MSettings.{name}: expected an integer >= 1, got {value!r}")
        smoothing = self.smoothing_rounds
        if not isinstance(smoothing, int) or isinstance(smoothing, bool) or smoothing < 0:
            raise ConfigError(f"GA2MSettings.smoothing_rounds: expected an integer >= 0, got {smoothing!r}")
        if not isinstance(self.n_jobs, int) or self.n_jobs == 0:
            raise ConfigError(f"GA2MSettings.n_jobs: expected a non-zero integer, got {self.n_jobs!r}")
        if not 0.0 <= self.eps < 0.5:
            raise ConfigError(f"GA2MSettings.eps: must lie in [0, 0.5), got {self.eps!r}")
        if self.prior_strength <= 0:
            raise ConfigError("GA2MSettings.prior_strength: must be > 0")
        if not 0.0 <= self.prior_clip < 0.5:
            raise ConfigError(f"GA2MSettings.prior_clip: must lie in [0, 0.5), got {self.prior_clip!r}")
        for name in ("shrinkage", "refit_growth"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"GA2MSettings.{name}: must be >= 0, got {getattr(self, name)!r}")
        if not isinstance(self.level_term, bool):
            raise ConfigError(f"GA2MSettings.level_term: expected true or false, got {self.level_term!r}")
        if not isinstance(self.search_folds, int) or self.search_folds < 2:
            raise ConfigError("GA2MSettings.search_folds: expected an integer >= 2")
        unknown = sorted(set(self.search_grid) - TUNABLE)
        if unknown:
            raise ConfigError(
                f"GA2MSettings.search_grid: {unknown[0]!r} is not a tunable EBM argument "
                f"(allowed: {', '.join(sorted(TUNABLE))})"
            )
        for key, values in self.search_grid.items():
            if not isinstance(values, tuple | list) or not values:
                raise ConfigError(f"GA2MSettings.search_grid.{key}: expected a non-empty list of values")

    def ebm_params(self) -> dict[str, Any]:
        """The tunable EBM arguments these settings start from."""
        return {
            "interactions": self.interactions,
            "learning_rate": self.learning_rate,
            "max_rounds": self.max_rounds,
            "early_stopping_rounds": self.early_stopping_rounds,
            "outer_bags": self.outer_bags,
            "smoothing_rounds": self.smoothing_rounds,
            "interaction_smoothing_rounds": self.smoothing_rounds,
        }
