"""Latent operator types by EM, and hierarchical shrinkage toward a pooled estimate.

The data are *cells*: a cell is one context (a tuple of feature values) at one level; every operator ``o``
has ``n[o, c]`` answers in cell ``c``, ``y[o, c]`` of them yes (approve at level 1 / no override at level
2). Two models of who answered:

* **Operator types** (:func:`fit_mixture`): ``K`` latent types, each with its own P(yes) per cell
  ``theta[k, c]``; every operator belongs to one type (unknown), with prior shares ``weights[k]``. EM
  alternates the posterior membership of each operator (E-step: a product of Bernoulli likelihoods over
  all of the operator's answers) with the type parameters (M-step: the membership-weighted counts of each
  cell, plus ``prior_strength`` pseudo-answers at ``prior_mean[c]``, so that a type with no answers in a
  cell falls back to the pooled estimate). Operators who answer alike end up in one type and pool their
  data. :func:`select_types` chooses ``K`` by held-out log-likelihood: the records are split into folds
  (seeded), each ``K`` is fitted on all folds but one and scored on the answers of the left-out fold (an
  operator's membership comes from its training answers), and the smallest ``K`` within ``margin`` nats of
  the best total is kept (parsimony: identical operators collapse to one type). The folds are stratified
  by operator, so every operator has training answers in every fold.
* **Per-operator shrinkage** (:func:`shrinkage_strength`): ``P_o(c) = (y[o, c] + s * p[c]) / (n[o, c] + s)``
  with the pooled estimate ``p[c]`` as prior mean; the strength ``s`` is chosen by empirical Bayes, the
  beta-binomial marginal likelihood of every operator's counts. Operators who agree make ``s`` large (every
  operator looks like the pool); operators who disagree make it small; an operator with few answers stays
  near the pool either way.

The data are (operators x cells) arrays; 50,000 records aggregate with one ``bincount`` (``benchmarks/em.py``
measures it). The EM iterations are one compiled loop (numba): a run's arrays are small (a few operators,
tens of cells), where whole-array numpy spent most of a fit calling numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.special import betaln

from multicas.errors import ConfigError

_CLIP = 1e-6
#: Candidate shrinkage strengths of :func:`shrinkage_strength` (pseudo-answers), log-spaced.
STRENGTH_GRID: np.ndarray = np.geomspace(0.25, 1024.0, 25)


@dataclass(frozen=True, slots=True, kw_only=True)
class MixtureSettings:
    """How operator types are learned.

    Attributes:
        max_types: the largest K tried (never more than the number of operators).
        prior_strength: pseudo-answers at the pooled estimate in every type's cell (M-step smoothing).
        restarts: EM starts per fit (one from distant operators, the rest from random memberships).
        max_iter, tol: EM stops after ``max_iter`` iterations or when the log-likelihood gains < ``tol``.
        folds: folds of the held-out choice of K.
        margin: a larger K must beat the smaller one's held-out log-likelihood by more than this many nats
            (in total over the held-out answers) to be chosen.
        seed: the seed of the folds and the random starts (fixed, so the same data give the same types).
    """

    max_types: int = 4
    prior_strength: float = 2.0
    restarts: int = 2
    max_iter: int = 200
    tol: float = 1e-5
    folds: int = 3
    margin: float = 3.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("max_types", "restarts", "max_iter"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"MixtureSettings.{name}: expected an integer >= 1, got {value!r}")
        if not isinstance(self.folds, int) or self.folds < 2:
            raise ConfigError(f"MixtureSettings.folds: expected an integer >= 2, got {self.folds!r}")
        if not self.prior_strength > 0 or not self.tol > 0 or not self.margin >= 0:
            raise ConfigError("MixtureSettings: prior_strength and tol must be > 0, margin >= 0")


@dataclass(frozen=True, slots=True)
class Mixture:
    """A fitted mixture of operator types.

    Attributes:
        membership: (n_operators, K) posterior P(type | the operator's answers); rows sum to 1.
        theta: (K, n_cells) P(yes) of each type in each cell.
        weights: (K,) prior type shares.
        loglik: the training log-likelihood (binomial coefficients left out).
        heldout: per K tried, the held-out log-likelihood (empty when K was not chosen by folds).
    """

    membership: np.ndarray
    theta: np.ndarray
    weights: np.ndarray
    loglik: float
    heldout: tuple[float, ...] = ()

    @property
    def k(self) -> int:
        """The number of types."""
        return int(self.theta.shape[0])

    def labels(self) -> np.ndarray:
        """Each operator's most likely type."""
        return np.asarray(np.argmax(self.membership, axis=1), dtype=np.int64)

    def operator_theta(self) -> np.ndarray:
        """(n_operators, n_cells): each operator's P(yes), averaged over its soft membership."""
        return np.asarray(self.membership @ self.theta)


def cell_counts(
    operator: np.ndarray, cell: np.ndarray, yes: np.ndarray, n_operators: int, n_cells: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(n, y)``, each (n_operators, n_cells): answers and yes answers per operator and cell."""
    flat = np.asarray(operator, dtype=np.int64) * n_cells + np.asarray(cell, dtype=np.int64)
    size = n_operators * n_cells
    n = np.bincount(flat, minlength=size).astype(float).reshape(n_operators, n_cells)
    y = np.bincount(flat, weights=np.asarray(yes, dtype=float), minlength=size).reshape(n_operators, n_cells)
    return n, y


def pooled_rate(n: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The pooled posterior-mean P(yes) per cell under a uniform prior: ``(sum y + 1) / (sum n + 2)``."""
    return (y.sum(axis=0) + 1.0) / (n.sum(axis=0) + 2.0)


@numba.njit(cache=True, nogil=True)
def _m_step(
    n: np.ndarray, y: np.ndarray, r: np.ndarray, prior_mean: np.ndarray, strength: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each type's rate per cell, shrunk toward ``prior_mean`` with ``strength``, and the types' weights
    (compiled: :func:`_em_loop` calls it every iteration)."""
    n_ops, n_cells = n.shape
    k = r.shape[1]
    theta = np.empty((k, n_cells))
    weights = np.empty(k)
    for t in range(k):
        total = 0.0
        for o in range(n_ops):
            total += r[o, t]
        weights[t] = (total + 1e-3) / (n_ops + 1e-3 * k)
        for c in range(n_cells):
            num = 0.0
            den = 0.0
            for o in range(n_ops):
                num += r[o, t] * y[o, c]
                den += r[o, t] * n[o, c]
            theta[t, c] = (num + strength * prior_mean[c]) / (den + strength)
    return theta, weights


def _spread_start(n: np.ndarray, y: np.ndarray, k: int, prior_mean: np.ndarray, strength: float) -> np.ndarray:
    """Hard memberships around ``k`` mutually distant operators (farthest-point on smoothed rates)."""
    rates = (y + strength * prior_mean) / (n + strength)
    weight = np.sqrt(n.sum(axis=0) + 1.0)
    centres = [int(np.argmax(n.sum(axis=1)))]
    dist = (((rates - rates[centres[0]]) * weight) ** 2).sum(axis=1)
    for _ in range(1, k):
        centres.append(int(np.argmax(dist)))
        dist = np.minimum(dist, (((rates - rates[centres[-1]]) * weight) ** 2).sum(axis=1))
    d = (((rates[:, None, :] - rates[None, centres, :]) * weight) ** 2).sum(axis=2)
    r = np.zeros((n.shape[0], k))
    r[np.arange(n.shape[0]), np.argmin(d, axis=1)] = 1.0
    return r


def fit_mixture(
    n: np.ndarray,
    y: np.ndarray,
    k: int,
    prior_mean: np.ndarray,
    settings: MixtureSettings | None = None,
    rng: np.random.Generator | None = None,
) -> Mixture:
    """EM for ``k`` operator types on counts ``n``, ``y`` (see the module docstring); the best of the restarts."""
    settings = settings or MixtureSettings()
    rng = rng if rng is not None else np.random.default_rng(settings.seed)
    n_ops = n.shape[0]
    k = max(1, min(k, n_ops))
    best = _em(n, y, _spread_start(n, y, k, prior_mean, settings.prior_strength), prior_mean, settings)
    for _ in range(1, settings.restarts if k > 1 else 1):
        other = _em(n, y, rng.dirichlet(np.ones(k), size=n_ops), prior_mean, settings)
        if other.loglik > best.loglik + 1e-9:
            best = other
    return _canonical(best)


def _em(n: np.ndarray, y: np.ndarray, r: np.ndarray, prior_mean: np.ndarray, settings: MixtureSettings) -> Mixture:
    """EM from the memberships ``r`` until the log-likelihood settles (the loop is :func:`_em_loop`)."""
    strength = settings.prior_strength
    n, y, r, prior_mean = (np.array(a, dtype=np.float64, order="C") for a in (n, y, r, prior_mean))
    r, loglik = _em_loop(n, y, r, prior_mean, float(strength), int(settings.max_iter), float(settings.tol))
    theta, weights = _m_step(n, y, r, prior_mean, strength)
    return Mixture(membership=r, theta=theta, weights=weights, loglik=loglik)


@numba.njit(cache=True, nogil=True)
def _em_loop(
    n: np.ndarray, y: np.ndarray, r: np.ndarray, prior_mean: np.ndarray, strength: float, max_iter: int, tol: float
) -> tuple[np.ndarray, float]:
    """The EM iterations of :func:`_em` as loops: :func:`_m_step` (theta clipped to [1e-6, 1 - 1e-6] for
    its logarithms), each operator's Bernoulli log-likelihood under each type plus the
    type's log weight, the posterior memberships (a stable log-sum-exp per operator); stops once the
    log-likelihood gains less than ``tol`` relative to it. Compiled: the arrays are small (operators x cells,
    a few types) and the numpy version spent most of its time calling numpy (24 ms per fit, 16 fits per
    episode in a fleet of agent processes)."""
    n_ops, n_cells = n.shape
    k = r.shape[1]
    joint = np.empty(k)
    previous = -np.inf
    loglik = -np.inf
    for _ in range(max_iter):
        theta, weights = _m_step(n, y, r, prior_mean, strength)
        clipped = np.minimum(np.maximum(theta, _CLIP), 1.0 - _CLIP)
        log_t, log_f, log_w = np.log(clipped), np.log1p(-clipped), np.log(weights)
        loglik = 0.0
        for o in range(n_ops):
            top = -np.inf
            for t in range(k):
                acc = log_w[t]
                for c in range(n_cells):
                    if n[o, c] != 0.0:
                        acc += y[o, c] * log_t[t, c] + (n[o, c] - y[o, c]) * log_f[t, c]
                joint[t] = acc
                top = max(top, acc)
            norm = 0.0
            for t in range(k):
                norm += math.exp(joint[t] - top)
            norm = top + math.log(norm)
            for t in range(k):
                r[o, t] = math.exp(joint[t] - norm)
            loglik += norm
        if loglik - previous < tol * (1.0 + abs(loglik)):
            break
        previous = loglik
    return r, loglik


def _canonical(mix: Mixture) -> Mixture:
    """Types numbered by their first operator (operator order), so equal data give equal labels."""
    labels = np.argmax(mix.membership, axis=1)
    first = [
        int(np.flatnonzero(labels == t)[0]) if (labels == t).any() else mix.membership.shape[0] + t
        for t in range(mix.k)
    ]
    order = np.argsort(first, kind="stable")
    return Mixture(
        membership=mix.membership[:, order],
        theta=mix.theta[order],
        weights=mix.weights[order],
        loglik=mix.loglik,
        heldout=mix.heldout,
    )


def heldout_loglik(n: np.ndarray, y: np.ndarray, p: np.ndarray) -> float:
    """Bernoulli log-likelihood of answers ``(n, y)`` under per-operator-and-cell P(yes) ``p``."""
    q = np.clip(p, _CLIP, 1.0 - _CLIP)
    return float((y * np.log(q) + (n - y) * np.log1p(-q)).sum())


def _folds(operator: np.ndarray, folds: int, rng: np.random.Generator) -> np.ndarray:
    """A fold per record, stratified by operator: each operator's records, in a random order, dealt out in turn."""
    order = np.lexsort((rng.permutation(len(operator)), operator))
    sorted_ops = operator[order]
    starts = np.flatnonzero(np.r_[True, sorted_ops[1:] != sorted_ops[:-1]])
    within = np.arange(len(order)) - np.repeat(starts, np.diff(np.r_[starts, len(order)]))
    out = np.empty(len(order), dtype=np.int64)
    out[order] = within % folds
    return out


def select_types(
    operator: np.ndarray,
    cell: np.ndarray,
    yes: np.ndarray,
    n_operators: int,
    n_cells: int,
    settings: MixtureSettings | None = None,
    prior_mean: np.ndarray | None = None,
) -> Mixture:
    """Choose K by held-out log-likelihood (see the module docstring) and fit it on every record.

    Args:
        operator, cell, yes: per record, its operator index, cell index and answer.
        n_operators, n_cells: the index ranges.
        settings: the mixture settings (``max_types``, ``folds``, ``margin``, ``seed`` ...).
        prior_mean: the final fit's prior mean per cell (default: the pooled rate of every record).
    """
    settings = settings or MixtureSettings()
    rng = np.random.default_rng(settings.seed)
    n, y = cell_counts(operator, cell, yes, n_operators, n_cells)
    k_max = max(1, min(settings.max_types, n_operators))
    mean = pooled_rate(n, y) if prior_mean is None else np.asarray(prior_mean, dtype=float)
    if k_max == 1 or len(yes) < 2 * settings.folds:
        return fit_mixture(n, y, 1, mean, settings, rng)
    fold = _folds(np.asarray(operator, dtype=np.int64), settings.folds, rng)
    scores = np.zeros(k_max)
    for f in range(settings.folds):
        test = fold == f
        n_te, y_te = cell_counts(operator[test], cell[test], yes[test], n_operators, n_cells)
        n_tr, y_tr = n - n_te, y - y_te
        base = pooled_rate(n_tr, y_tr)
        for k in range(1, k_max + 1):
            mix = fit_mixture(n_tr, y_tr, k, base, settings, rng)
            scores[k - 1] += heldout_loglik(n_te, y_te, mix.operator_theta())
    best = float(scores.max())
    k = int(np.flatnonzero(scores >= best - settings.margin)[0]) + 1
    mix = fit_mixture(n, y, k, mean, settings, rng)
    return Mixture(
        membership=mix.membership,
        theta=mix.theta,
        weights=mix.weights,
        loglik=mix.loglik,
        heldout=tuple(float(s) for s in scores),
    )


class TypeChoice:
    """:func:`select_types` whose choice of K is kept while the data grow by less than ``regrow`` (a factor):
    a refit on a few new records re-runs EM for the kept K only, not the folds for every K.

    One choice is kept per ``key`` (e.g. the action and its features).
    """

    def __init__(self, settings: MixtureSettings | None = None, regrow: float = 1.25) -> None:
        self.settings = settings or MixtureSettings()
        self.regrow = regrow
        self._kept: dict[object, tuple[int, int, int]] = {}  # key -> (rows, operators, K)

    def select(
        self,
        key: object,
        operator: np.ndarray,
        cell: np.ndarray,
        yes: np.ndarray,
        n_operators: int,
        n_cells: int,
        prior_mean: np.ndarray | None = None,
    ) -> Mixture:
        """The mixture of the kept K, or of a K chosen anew (see the class docstring)."""
        kept = self._kept.get(key)
        rows = len(yes)
        if kept is not None and kept[1] == n_operators and rows < kept[0] * self.regrow:
            n, y = cell_counts(operator, cell, yes, n_operators, n_cells)
            mean = pooled_rate(n, y) if prior_mean is None else prior_mean
            return fit_mixture(n, y, kept[2], mean, self.settings)
        mix = select_types(operator, cell, yes, n_operators, n_cells, self.settings, prior_mean)
        self._kept[key] = (rows, n_operators, mix.k)
        return mix


def shrinkage_strength(n: np.ndarray, y: np.ndarray, prior_mean: np.ndarray, grid: np.ndarray = STRENGTH_GRID) -> float:
    """The empirical-Bayes strength ``s`` of ``Beta(s p, s (1 - p))`` priors around ``prior_mean`` (per cell):
    the grid value that maximises the beta-binomial marginal likelihood of every operator's counts."""
    seen = n > 0
    if not seen.any():
        return float(grid[-1])
    p = np.clip(np.broadcast_to(prior_mean, n.shape)[seen], 1e-3, 1.0 - 1e-3)
    nn, yy = n[seen], y[seen]
    a = grid[:, None] * p[None, :]
    b = grid[:, None] * (1.0 - p)[None, :]
    ll = (betaln(yy + a, nn - yy + b) - betaln(a, b)).sum(axis=1)
    return float(grid[int(np.argmax(ll))])
