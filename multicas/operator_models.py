"""Who answered: feedback profiles lambda that model each operator, or latent operator types.

Every record names the operator who answered it. Three models use that name differently
(``--operator-model``):

* ``pooled``: one profile for everyone (the operator is ignored; the base profile itself);
* ``per-operator``: one profile per operator id, partially pooled: ``P_o(c) = (y_oc + s p(c)) / (n_oc + s)``
  over the cells ``c`` (active-feature context x level), where ``p`` is the pooled base profile (GA2M or
  counts) and the strength ``s`` is chosen by empirical Bayes (:func:`multicas.mixture.shrinkage_strength`).
  An operator with few answers borrows strength from the pool: its prediction stays near the pooled one;
* ``mixture``: ``K`` latent operator types learned by EM over operator ids (:mod:`multicas.mixture`; soft
  membership per operator, one P(yes) per type and cell, shrunk toward the pooled profile with an
  empirical-Bayes strength as above), ``K`` chosen by held-out log-likelihood. Operators who answer alike
  share a type and pool their data; with one type the model *is* the pooled profile.

For planning, :meth:`OperatorProfile.predict_yes` gives the **expected** lambda under the assignment
distribution, ``sum_o w_o P_o(c)``, with ``w_o`` the share of the fitted records that operator ``o``
answered. A robot fits its profiles on its own records, so under ``fixed`` assignment this is its own
operator, under ``round_robin`` and ``least_busy`` the shares it observed. Nothing here knows the pool's
rules or its assignment policy: only the operator ids in the records. Unseen cells get the pooled
prediction.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from multicas.errors import ConfigError, NotFittedError
from multicas.feedback import FeedbackProfile, FeedbackTable
from multicas.mixture import Mixture, MixtureSettings, TypeChoice, cell_counts, fit_mixture, shrinkage_strength

#: The operator models a run can use (``--operator-model``).
OPERATOR_MODELS: tuple[str, ...] = ("pooled", "per-operator", "mixture")
#: The operator model of a run unless told otherwise (``multicas run``, ``multicas discovery``).
DEFAULT_OPERATOR_MODEL = "mixture"


def context_cells(codes: np.ndarray, levels: np.ndarray, cardinality: Sequence[int]) -> np.ndarray:
    """One integer per (codes, level) row: the cell key (codes outside a column's range count as unknown)."""
    key = np.zeros(len(levels), dtype=np.int64)
    for j, card in enumerate(cardinality):
        col = np.asarray(codes[:, j], dtype=np.int64)
        col = np.where((col < -1) | (col >= card), -1, col)
        key = key * (card + 1) + (col + 1)
    return key * 3 + np.clip(np.asarray(levels, dtype=np.int64), 0, 2)


@dataclass(frozen=True, slots=True)
class Cells:
    """The records of a table grouped by operator and cell.

    Attributes:
        operators: the operator ids, sorted.
        keys: the sorted cell keys (:func:`context_cells`).
        codes, levels: one representative (codes over the features, level) per cell.
        operator, cell: per record, its operator index and cell index.
        n, y: (n_operators, n_cells) answers and yes answers.
    """

    operators: tuple[str, ...]
    keys: np.ndarray
    codes: np.ndarray
    levels: np.ndarray
    operator: np.ndarray
    cell: np.ndarray
    n: np.ndarray
    y: np.ndarray


def table_cells(table: FeedbackTable, features: Sequence[str]) -> Cells:
    """Group the rows of ``table`` by operator and by cell over ``features``."""
    idx = table.column_indices(features)
    codes = np.asarray(table.codes[:, idx])
    card = [table.cardinality[i] for i in idx]
    keys, first, cell = np.unique(context_cells(codes, table.level, card), return_index=True, return_inverse=True)
    operators, operator = np.unique(np.asarray(table.operator, dtype=str), return_inverse=True)
    n, y = cell_counts(operator, cell, table.yes, len(operators), len(keys))
    return Cells(
        operators=tuple(str(o) for o in operators),
        keys=keys,
        codes=codes[first],
        levels=np.asarray(table.level[first], dtype=np.int64),
        operator=np.asarray(operator, dtype=np.int64),
        cell=np.asarray(cell, dtype=np.int64),
        n=n,
        y=y,
    )


@dataclass(eq=False)
class OperatorProfile:
    """lambda with operators: a pooled base profile and per-operator (or per-type) deviations from it.

    Implements :class:`multicas.feedback.FeedbackProfile` (see the module docstring).

    Args (dataclass fields):
        base: the pooled profile (GA2M or counts), fitted on every row.
        model: ``per-operator`` or ``mixture``.
        mixture: the EM settings (``mixture`` only).
    """

    base: FeedbackProfile
    model: str = "mixture"
    mixture: MixtureSettings = field(default_factory=MixtureSettings)
    features: tuple[str, ...] = ()
    #: The operator ids seen in the last fit, sorted.
    operators: tuple[str, ...] = ()
    #: The last fit's share of the rows each operator answered (the assignment distribution).
    shares: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: The fitted mixture (``mixture`` only).
    types: Mixture | None = None
    #: The empirical-Bayes strength of the shrinkage toward the pooled profile (NaN for one type).
    strength: float = float("nan")
    _cardinality: tuple[int, ...] = ()
    _keys: np.ndarray | None = None
    _theta: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (n_operators, n_cells)
    _choice: TypeChoice | None = None

    def __post_init__(self) -> None:
        if self.model not in OPERATOR_MODELS[1:]:
            raise ConfigError(f"OperatorProfile.model must be per-operator or mixture, got {self.model!r}")

    def fit(self, table: FeedbackTable, features: Sequence[str]) -> OperatorProfile:
        """Fit the base profile on every row, then the operators' deviations from it; returns self."""
        self.features = tuple(features)
        self.base.fit(table, self.features)
        idx = table.column_indices(self.features)
        self._cardinality = tuple(table.cardinality[i] for i in idx)
        cells = table_cells(table, self.features)
        self.operators = cells.operators
        self._keys = cells.keys
        total = cells.n.sum()
        self.shares = cells.n.sum(axis=1) / total if total else np.zeros(len(cells.operators))
        if not len(cells.keys):
            self._theta = np.zeros((0, 0))
            return self
        pooled = np.clip(self.base.predict_yes(cells.codes, cells.levels), 1e-6, 1 - 1e-6)
        if self.model == "per-operator":
            self.strength = shrinkage_strength(cells.n, cells.y, pooled)
            self._theta = (cells.y + self.strength * pooled) / (cells.n + self.strength)
            return self
        if self._choice is None:
            self._choice = TypeChoice(self.mixture)
        chosen = self._choice.select(
            self.features, cells.operator, cells.cell, table.yes, len(cells.operators), len(cells.keys)
        )
        if chosen.k == 1:
            self.types = chosen
            self._theta = np.broadcast_to(pooled, cells.n.shape).copy()
            return self
        fitted = fit_mixture(cells.n, cells.y, chosen.k, pooled, self.mixture)
        # The types' cells shrink toward the pooled profile as strongly as the data say (empirical Bayes).
        n_type, y_type = fitted.membership.T @ cells.n, fitted.membership.T @ cells.y
        self.strength = shrinkage_strength(n_type, y_type, pooled)
        theta = (y_type + self.strength * pooled) / (n_type + self.strength)
        self.types = Mixture(fitted.membership, theta, fitted.weights, fitted.loglik, chosen.heldout)
        self._theta = self.types.operator_theta()
        return self

    def _cell_of(self, codes: np.ndarray, levels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per row: its cell index and whether the cell was seen in the fit."""
        if self._keys is None:
            raise NotFittedError("OperatorProfile used before fit")
        keys = context_cells(np.asarray(codes), levels, self._cardinality)
        if not len(self._keys):
            return np.zeros(len(keys), dtype=np.int64), np.zeros(len(keys), dtype=bool)
        pos = np.clip(np.searchsorted(self._keys, keys), 0, len(self._keys) - 1)
        return pos, self._keys[pos] == keys

    def predict_yes(self, codes: np.ndarray, levels: np.ndarray) -> np.ndarray:
        """The expected P(yes) under the fitted assignment shares (the pooled prediction in unseen cells)."""
        pooled = self.base.predict_yes(codes, levels)
        pos, seen = self._cell_of(codes, levels)
        if not seen.any():
            return pooled
        expected = self.shares @ self._theta[:, pos]
        return np.asarray(np.where(seen, expected, pooled))

    def predict_operator(self, codes: np.ndarray, levels: np.ndarray, operators: Sequence[str]) -> np.ndarray:
        """P(yes) of each row as answered by the named operator (an operator not seen in the fit: the expected
        P(yes) of :meth:`predict_yes`)."""
        out = self.predict_yes(codes, levels)
        pos, seen = self._cell_of(codes, levels)
        index = {o: i for i, o in enumerate(self.operators)}
        who = np.array([index.get(str(o), -1) for o in operators], dtype=np.int64)
        known = seen & (who >= 0)
        out[known] = self._theta[who[known], pos[known]]
        return out

    def operator_types(self) -> dict[str, int]:
        """Each operator's most likely type (``mixture``), or its own number (``per-operator``)."""
        if self.types is None:
            return {o: i for i, o in enumerate(self.operators)}
        return {o: int(t) for o, t in zip(self.operators, self.types.labels(), strict=True)}


def wrap_factory(
    base: Callable[[], FeedbackProfile], model: str, mixture: MixtureSettings | None = None
) -> Callable[[], FeedbackProfile]:
    """A factory of profiles with operator model ``model`` over fresh profiles from ``base``.

    Raises:
        ConfigError: an unknown operator model.
    """
    if model not in OPERATOR_MODELS:
        raise ConfigError(f"unknown operator model {model!r} (allowed: {', '.join(OPERATOR_MODELS)})")
    if model == "pooled":
        return base
    return _OperatorFactory(base, model, mixture or MixtureSettings())


class _OperatorFactory:
    """Fresh operator profiles over fresh base profiles (a class, not a closure, so that a run's resume
    point can hold it)."""

    def __init__(self, base: Callable[[], FeedbackProfile], model: str, mixture: MixtureSettings) -> None:
        self.base = base
        self.model = model
        self.mixture = mixture

    def __call__(self) -> FeedbackProfile:
        return OperatorProfile(base=self.base(), model=self.model, mixture=self.mixture)


def predict_by_operator(profile: FeedbackProfile, table: FeedbackTable, rows: np.ndarray | slice) -> np.ndarray:
    """P(yes) of the selected rows of ``table`` as answered by the row's own operator (pooled profiles
    ignore who answered)."""
    idx = table.column_indices(profile.features)
    codes = table.codes[rows][:, idx]
    levels = table.level[rows]
    if isinstance(profile, OperatorProfile):
        return profile.predict_operator(codes, levels, [str(o) for o in table.operator[rows]])
    return np.asarray(profile.predict_yes(codes, levels))
