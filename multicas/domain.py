"""The campus delivery domain of one robot, as a sparse SSP built from the robot's active features.

States: a plain cell or office is ``(row, col)``; a door cell is
``(row, col, heading, state)`` and a crosswalk cell ``(row, col, heading, traffic)``, where the heading is
the direction the robot entered from. Active *global* features (time of day, ...) never change during an
episode, so they form a context that multiplies the state space: a state is ``(context, cell, heading,
dynamic value)``. Fixed obstacle features (size, visibility, ...) are per cell and do not add states;
they only change what the feedback profile is asked about each state.

Actions are the seven of :data:`multicas.types.ACTIONS`. Moves are deterministic; a closed door or a
crosswalk blocks the move in its heading until ``open`` / ``cross``; ``wait`` changes the traffic of a
crosswalk; every other inapplicable action is a no-op. Every action costs 1 outside the goal.

The robot's model is deliberately not the world: it assumes a door it reaches is closed and that the
traffic on entry follows the campus's entry distribution.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from multicas.campus import BLOCKED, DOOR_CLOSED, DOOR_OPEN, DYNAMIC_FEATURE, GLOBAL, KINDS, TOKEN_KIND, Campus
from multicas.errors import ConfigError
from multicas.types import ACTION_INDEX, CROSS, MOVE_DELTAS, N_ACTIONS, OBSTACLE_ACTION, OPEN, WAIT

NO_HEADING = -1

#: A state key: (context values, row, col, heading or -1, dynamic value or "").
StateKey = tuple[tuple[str, ...], int, int, int, str]
#: Active features per kind ("door", "crosswalk", "global") -> feature names. A kind's entry lists its own
#: features (campus order), then the global features discovered at its obstacles, which only its contexts
#: distinguish; ``"global"`` lists the global features every kind's contexts distinguish (the campus's
#: initially active ones). The state space distinguishes every global feature some kind reads
#: (:func:`state_globals`).
FeatureSet = Mapping[str, tuple[str, ...]]


def complete_features(campus: Campus) -> dict[str, tuple[str, ...]]:
    """The complete feature space F of ``campus`` as a feature set (every feature active)."""
    return {kind: tuple(campus.features[kind]) for kind in (*KINDS, GLOBAL)}


def is_newer_update(version: int | None, held: int) -> bool:
    """Whether a feature update numbered ``version`` (None: unnumbered, always taken) replaces the features of
    version ``held``: an agent applies it, and the world's fleet follows it, by this one rule."""
    return version is None or version > held


def normalise_features(campus: Campus, active: FeatureSet) -> dict[str, tuple[str, ...]]:
    """Validate ``active`` against ``campus`` and order each kind's features as the campus declares them:
    a kind's own features, then the global ones only it reads (a global every kind reads is listed once,
    under ``"global"``)."""
    result: dict[str, tuple[str, ...]] = {}
    for kind in (GLOBAL, *KINDS):
        names = set(active.get(kind, ()))
        allowed = campus.features[kind] if kind == GLOBAL else campus.kind_features(kind)
        unknown = names - set(allowed)
        if unknown:
            raise ConfigError(f"{campus.source}: active.{kind}: unknown feature {sorted(unknown)[0]!r}")
        result[kind] = tuple(f for f in allowed if f in names and (kind == GLOBAL or f not in result[GLOBAL]))
    for kind, dyn in DYNAMIC_FEATURE.items():
        if dyn not in result[kind]:
            raise ConfigError(f"{campus.source}: active.{kind}: the dynamic feature {dyn!r} must stay active")
    return {kind: result[kind] for kind in (*KINDS, GLOBAL)}  # the kinds first, as a campus lists them


def kind_features(active: FeatureSet, kind: str) -> tuple[str, ...]:
    """The features the contexts at an obstacle of ``kind`` distinguish under ``active`` (normalised): the
    kind's own, the global ones discovered there, then the global ones every kind reads."""
    return (*active[kind], *active[GLOBAL])


def state_globals(campus: Campus, active: FeatureSet) -> tuple[str, ...]:
    """The global features a state space over ``active`` distinguishes: every one some kind reads, in campus
    order."""
    read = set(active.get(GLOBAL, ())).union(*(active.get(kind, ()) for kind in KINDS))
    return tuple(f for f in campus.global_features if f in read)


@dataclass(frozen=True, eq=False)
class DomainModel:
    """One robot's domain SSP pieces for one campus and one active feature set.

    Attributes:
        campus: the campus.
        active: the active features per kind (normalised).
        states: the state keys, indexed by state number.
        transitions: T as CSR, shape ``(n_states * N_ACTIONS, n_states)``.
        human_transitions: tau, the most likely outcome of each action, same shape.
        costs: C(s, a) = 1, shape ``(n_states, N_ACTIONS)``.
        obstacle_action: per state, the obstacle action index (open at a closed door, cross at a
            crosswalk) or -1; these are the state-actions a human weighs in on.
    """

    campus: Campus
    active: Mapping[str, tuple[str, ...]]
    states: tuple[StateKey, ...]
    transitions: sp.csr_matrix
    human_transitions: sp.csr_matrix
    costs: np.ndarray
    obstacle_action: np.ndarray

    @property
    def n_states(self) -> int:
        """Number of domain states."""
        return len(self.states)

    @cached_property
    def index(self) -> dict[StateKey, int]:
        """State key -> state number."""
        return {key: i for i, key in enumerate(self.states)}

    @cached_property
    def contexts(self) -> tuple[tuple[str, ...], ...]:
        """Every combination of the state space's global feature values (one empty context when none)."""
        return _contexts(self.campus, self.globals)

    @cached_property
    def globals(self) -> tuple[str, ...]:
        """The global features the states distinguish (:func:`state_globals`), in the order of a context."""
        return state_globals(self.campus, self.active)

    @cached_property
    def obstacle_states(self) -> np.ndarray:
        """State numbers of closed doors and crosswalks: where level-optimality is measured."""
        return np.flatnonzero(self.obstacle_action >= 0)

    @cached_property
    def flagged(self) -> np.ndarray:
        """Boolean ``(n_states, N_ACTIONS)``: the obstacle state-actions a human gives feedback on."""
        mask = np.zeros((self.n_states, N_ACTIONS), dtype=bool)
        states = self.obstacle_states
        mask[states, self.obstacle_action[states]] = True
        return mask

    @cached_property
    def heading_occurs(self) -> np.ndarray:
        """Boolean per state: whether a robot can be in it, as far as its heading goes.

        A door or crosswalk state records the heading the robot entered with, so the cell behind it (one
        step against the heading) must be one a robot can stand on; a heading out of a wall never occurs.
        Plain cells have no heading and always count.
        """
        occurs = np.ones(self.n_states, dtype=bool)
        for i, (_, row, col, heading, _) in enumerate(self.states):
            if heading != NO_HEADING:
                dr, dc = MOVE_DELTAS[heading]
                occurs[i] = self.campus.token(row - dr, col - dc) != BLOCKED
        return occurs

    def kind(self, state: int) -> str | None:
        """The obstacle kind of ``state`` ("door" / "crosswalk") or None for a plain cell."""
        _, row, col, _, _ = self.states[state]
        return TOKEN_KIND.get(self.campus.grid[row][col])

    def features(self, state: int) -> dict[str, str]:
        """The values of the active features the robot senses in ``state``: its kind's own, then every global
        feature the states distinguish (empty for plain cells)."""
        ctx, row, col, _, dyn = self.states[state]
        kind = self.kind(state)
        if kind is None:
            return {}
        fixed = self.campus.obstacles[(row, col)].features
        own = (f for f in self.active[kind] if f not in self.campus.global_features)
        values = {f: (dyn if f == DYNAMIC_FEATURE[kind] else fixed[f]) for f in own}
        values.update(zip(self.globals, ctx, strict=True))
        return values

    @cached_property
    def _codes(self) -> dict[str, tuple[tuple[str, ...], np.ndarray]]:
        return {}

    def feature_codes(self, kind: str) -> tuple[tuple[str, ...], np.ndarray]:
        """The features contexts of ``kind`` distinguish (:func:`kind_features`) and their value codes (campus value
        order) in every state, shape ``(n_states, n_features)``; -1 in states of another kind. Read-only,
        computed once per domain."""
        cached = self._codes.get(kind)
        if cached is not None:
            return cached
        names = kind_features(self.active, kind)
        lookups = [{v: i for i, v in enumerate(self.campus.feature_values(kind, f))} for f in names]
        codes = np.full((self.n_states, len(names)), -1, dtype=np.int16)
        grid = self.campus.grid
        # The features of a state are its cell's, its dynamic value and its context's: the headings of one
        # cell share them (one lookup per distinct (context, cell, dynamic value)).
        known: dict[tuple[tuple[str, ...], int, int, str], list[int]] = {}
        for s, (ctx, row, col, _, dyn) in enumerate(self.states):
            if TOKEN_KIND.get(grid[row][col]) != kind:
                continue
            row_codes = known.get((ctx, row, col, dyn))
            if row_codes is None:
                values = self.features(s)
                row_codes = [lookup.get(values[f], -1) for f, lookup in zip(names, lookups, strict=True)]
                known[(ctx, row, col, dyn)] = row_codes
            codes[s] = row_codes
        codes.setflags(write=False)
        self._codes[kind] = (names, codes)
        return names, codes

    def cell_state(self, row: int, col: int, context: tuple[str, ...] = ()) -> int:
        """The state number of a plain cell or office."""
        return self.index[(context, row, col, NO_HEADING, "")]

    def goal_states(self, row: int, col: int) -> np.ndarray:
        """The goal state of an office cell in every context."""
        return np.array([self.cell_state(row, col, ctx) for ctx in self.contexts], dtype=np.int64)

    def project(self, complete: DomainModel) -> np.ndarray:
        """Map every state of ``complete`` (a model with more active features) to a state of this model.

        Only global features change the state space, so the map drops the global values this model
        does not use. Returns an int array of length ``complete.n_states``.
        """
        keep = [complete.globals.index(f) for f in self.globals]
        out = np.empty(complete.n_states, dtype=np.int64)
        for i, (ctx, row, col, heading, dyn) in enumerate(complete.states):
            out[i] = self.index[(tuple(ctx[k] for k in keep), row, col, heading, dyn)]
        return out

    def state_at(self, row: int, col: int, heading: int, dyn: str, globals_: Mapping[str, str]) -> int:
        """The state number for a robot pose as the world reports it."""
        ctx = tuple(globals_[f] for f in self.globals)
        if self.campus.grid[row][col] in TOKEN_KIND:
            return self.index[(ctx, row, col, heading, dyn)]
        return self.index[(ctx, row, col, NO_HEADING, "")]


def _contexts(campus: Campus, names: Sequence[str]) -> tuple[tuple[str, ...], ...]:
    return tuple(itertools.product(*(campus.global_features[f] for f in names)))


def build_domain(campus: Campus, active: FeatureSet | None = None) -> DomainModel:
    """Build the domain model of ``campus`` for the feature set ``active`` (the campus's own by default)."""
    active = normalise_features(campus, campus.active if active is None else active)
    base_states, base_rows, base_cols, base_probs, obstacle = _shared_base(campus)
    n_base = len(base_states)
    contexts = _contexts(campus, state_globals(campus, active))
    n_ctx = len(contexts)
    states = tuple((ctx, *key) for ctx in contexts for key in base_states)
    offsets = np.repeat(np.arange(n_ctx) * n_base, len(base_rows))
    rows = np.tile(base_rows, n_ctx) + offsets * N_ACTIONS
    cols = np.tile(base_cols, n_ctx) + offsets
    probs = np.tile(base_probs, n_ctx)
    n_states = n_base * n_ctx
    shape = (n_states * N_ACTIONS, n_states)
    transitions = sp.csr_matrix((probs, (rows, cols)), shape=shape)
    return DomainModel(
        campus=campus,
        active=active,
        states=states,
        transitions=transitions,
        human_transitions=most_likely_outcome(transitions),
        costs=np.ones((n_states, N_ACTIONS)),
        obstacle_action=np.tile(obstacle, n_ctx),
    )


def most_likely_outcome(transitions: sp.csr_matrix) -> sp.csr_matrix:
    """tau: keep, in each row, the successors of maximal probability, renormalised (ties share)."""
    csr = sp.csr_matrix(transitions)
    csr.sum_duplicates()
    counts = np.diff(csr.indptr)
    row_of = np.repeat(np.arange(csr.shape[0]), counts)
    row_max = np.zeros(csr.shape[0])
    np.maximum.at(row_max, row_of, csr.data)
    keep = csr.data >= row_max[row_of] - 1e-12
    kept_rows, kept_cols = row_of[keep], csr.indices[keep]
    totals = np.bincount(kept_rows, minlength=csr.shape[0])
    data = 1.0 / totals[kept_rows]
    return sp.csr_matrix((data, (kept_rows, kept_cols)), shape=csr.shape)


#: The context-free transitions of the campuses built last (the same for every feature set of a campus).
_BASE_CACHE_SIZE = 4
_BASE: list[tuple[Campus, tuple[list[tuple[int, int, int, str]], np.ndarray, np.ndarray, np.ndarray, np.ndarray]]] = []


def _shared_base(
    campus: Campus,
) -> tuple[list[tuple[int, int, int, str]], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_base_transitions` of ``campus``, computed once per campus object (read-only arrays)."""
    for known, base in _BASE:
        if known is campus:
            return base
    base = _base_transitions(campus)
    for array in base[1:]:
        array.flags.writeable = False
    _BASE.insert(0, (campus, base))
    del _BASE[_BASE_CACHE_SIZE:]
    return base


def _base_transitions(
    campus: Campus,
) -> tuple[list[tuple[int, int, int, str]], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """States and transitions of the context-free campus (vectorised over nothing: ~6k entries)."""
    traffic = campus.features["crosswalk"]["traffic"]
    states: list[tuple[int, int, int, str]] = []
    for r, line in enumerate(campus.grid):
        for c, token in enumerate(line):
            if token == "X":
                continue
            kind = TOKEN_KIND.get(token)
            if kind is None:
                states.append((r, c, NO_HEADING, ""))
            elif kind == "door":
                states.extend((r, c, h, v) for h in range(4) for v in (DOOR_CLOSED, DOOR_OPEN))
            else:
                states.extend((r, c, h, t) for h in range(4) for t in traffic)
    index = {key: i for i, key in enumerate(states)}
    rows: list[int] = []
    cols: list[int] = []
    probs: list[float] = []
    obstacle = np.full(len(states), -1, dtype=np.int64)

    def enter(row: int, col: int, heading: int) -> list[tuple[int, float]]:
        """Successors of moving into (row, col) with ``heading``; None-like empty list if blocked."""
        token = campus.token(row, col)
        if token == "X":
            return []
        kind = TOKEN_KIND.get(token)
        if kind is None:
            return [(index[(row, col, NO_HEADING, "")], 1.0)]
        if kind == "door":
            return [(index[(row, col, heading, DOOR_CLOSED)], 1.0)]
        return [
            (index[(row, col, heading, t)], float(p))
            for t, p in zip(traffic, campus.traffic_entry, strict=True)
            if p > 0
        ]

    for s, (r, c, heading, dyn) in enumerate(states):
        kind = TOKEN_KIND.get(campus.grid[r][c])
        for a in range(N_ACTIONS):
            succ: list[tuple[int, float]] = []
            if a < 4:
                blocked = kind is not None and a == heading and not (kind == "door" and dyn == DOOR_OPEN)
                if not blocked:
                    dr, dc = MOVE_DELTAS[a]
                    succ = enter(r + dr, c + dc, a)
            elif a == OPEN and kind == "door" and dyn == DOOR_CLOSED:
                succ = [(index[(r, c, heading, DOOR_OPEN)], 1.0)]
            elif a == CROSS and kind == "crosswalk":
                dr, dc = MOVE_DELTAS[heading]
                succ = enter(r + dr, c + dc, heading)
            elif a == WAIT and kind == "crosswalk":
                here = traffic.index(dyn)
                succ = [
                    (index[(r, c, heading, t)], float(p))
                    for t, p in zip(traffic, campus.traffic_matrix[here], strict=True)
                    if p > 0
                ]
            if not succ:
                succ = [(s, 1.0)]
            for target, p in succ:
                rows.append(s * N_ACTIONS + a)
                cols.append(target)
                probs.append(p)
        if kind == "crosswalk" or (kind == "door" and dyn == DOOR_CLOSED):
            obstacle[s] = ACTION_INDEX[OBSTACLE_ACTION[kind]]
    return states, np.array(rows), np.array(cols), np.array(probs), obstacle
