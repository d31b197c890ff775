"""Operator pool files and the simulated human operator.

A pool file is TOML with one ``[[operator]]`` table per operator::

    [pool]
    assignment = "round_robin"      # or "least_busy", "fixed"
    [[operator]]
    id = "op_paper"
    noise = 0.05                    # P(answer drawn uniformly from the level's two signals)
    response_steps = 1              # env steps an answer takes; the operator is busy meanwhile
    robots = [0, 2]                 # only with assignment = "fixed": the robots this operator serves
    [operator.approve]              # approve (l1) / no override (l2) when ANY clause matches
    door = [{ mechanism = ["push"], size = ["small"] }]
    crosswalk = [{ traffic = ["empty"] }]

A **population** of operators who share rules is one table with ``count``::

    [[operator]]
    id = "crowd"                    # the operators are crowd_1 .. crowd_8
    count = 8
    noise = [0.02, 0.10]            # a range: noise evenly spaced from the first to the last operator
    [operator.approve]
    door = [{ mechanism = ["push"] }]

``noise`` may be a number (every member alike) or ``[low, high]`` (only with ``count``); ``robots`` is not
allowed with ``count`` (list the operator on its own instead).

A clause is a table of feature -> accepted values, matched when every named feature has one of its
values. Clauses may name any feature of the kind or any global feature. A kind without rules is always
approved; so is every action that is not an obstacle action. Unknown features or values are load
errors, checked against the campus.

The simulated operator is pure: its answer is a function of (seed, operator, robot, episode, step)
and the situation, drawn from a counter-based generator, so message order never changes a result.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from multicas.campus import GLOBAL, KINDS, Campus
from multicas.errors import ConfigError
from multicas.toml_files import read_toml
from multicas.types import OBSTACLE_ACTION, SIGNALS_AT_LEVEL, Signal

ASSIGNMENTS: tuple[str, ...] = ("round_robin", "least_busy", "fixed")
BUILTIN_POOLS: tuple[str, ...] = ("paper", "default")
KIND_OF_ACTION: dict[str, str] = {action: kind for kind, action in OBSTACLE_ACTION.items()}

Clause = Mapping[str, frozenset[str]]


@dataclass(frozen=True, slots=True, kw_only=True)
class SimulatedOperator:
    """A simulated human authority with DNF approval rules and uniform answer noise."""

    id: str
    noise: float = 0.05
    response_steps: int = 1
    rules: Mapping[str, tuple[Clause, ...]] = field(default_factory=dict)
    robots: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not 0.0 <= self.noise <= 1.0:
            raise ConfigError(f"operator {self.id}: noise must lie in [0, 1], got {self.noise!r}")
        if self.response_steps < 0:
            raise ConfigError(f"operator {self.id}: response_steps must be >= 0")

    @property
    def key(self) -> int:
        """A stable integer for counter-based randomness."""
        return zlib.crc32(self.id.encode("utf-8"))

    def approves(self, action: str, features: Mapping[str, str]) -> bool:
        """The noiseless rule: would this operator let ``action`` happen in a situation with ``features``?"""
        kind = KIND_OF_ACTION.get(action)
        if kind is None or kind not in self.rules:
            return True
        return any(all(features.get(f) in values for f, values in clause.items()) for clause in self.rules[kind])

    def p_yes(self, action: str, features: Mapping[str, str]) -> float:
        """The exact TRUE probability of approve (level 1) / no override (level 2)."""
        rule = 1.0 if self.approves(action, features) else 0.0
        return (1.0 - self.noise) * rule + self.noise * 0.5

    def answer(self, action: str, level: int, features: Mapping[str, str], rng: np.random.Generator) -> Signal:
        """Draw a signal at level 1 or 2: with probability ``noise`` uniform over the level's signals."""
        yes_signal, no_signal = SIGNALS_AT_LEVEL[level]
        if rng.random() < self.noise:
            return yes_signal if rng.random() < 0.5 else no_signal
        return yes_signal if self.approves(action, features) else no_signal

    def answer_for(
        self, *, seed: int, robot: int, episode: int, step: int, action: str, level: int, features: Mapping[str, str]
    ) -> Signal:
        """The answer with counter-based randomness keyed on (seed, operator, robot, episode, step)."""
        rng = np.random.default_rng([seed, self.key, robot, episode, step])
        return self.answer(action, level, features, rng)


@dataclass(frozen=True, slots=True, kw_only=True)
class OperatorPool:
    """The operators of a pool file and how requests are assigned to them."""

    operators: tuple[SimulatedOperator, ...]
    assignment: str = "round_robin"
    source: str = ""

    def __post_init__(self) -> None:
        if not self.operators:
            raise ConfigError(f"{self.source}: the pool has no [[operator]]")
        if self.assignment not in ASSIGNMENTS:
            raise ConfigError(f"{self.source}: pool.assignment: unknown policy {self.assignment!r}")

    @property
    def ids(self) -> tuple[str, ...]:
        """Operator ids in file order."""
        return tuple(op.id for op in self.operators)

    def get(self, operator_id: str) -> SimulatedOperator:
        """The operator with ``operator_id``."""
        for op in self.operators:
            if op.id == operator_id:
                return op
        raise KeyError(operator_id)

    def fixed_operator(self, robot: int) -> SimulatedOperator:
        """Under fixed assignment: the operator serving ``robot`` (robots not listed go round robin)."""
        for op in self.operators:
            if robot in op.robots:
                return op
        return self.operators[robot % len(self.operators)]


def _fail(source: str, where: str, reason: str) -> ConfigError:
    return ConfigError(f"{source}: {where}: {reason}")


def parse_pool(data: Mapping[str, Any], campus: Campus, source: str) -> OperatorPool:
    """Validate a parsed pool document against ``campus``.

    Raises:
        ConfigError: naming the file, the key and the reason.
    """
    unknown = sorted(set(data) - {"pool", "operator"})
    if unknown:
        raise _fail(source, "top level", f"unknown key {unknown[0]!r}")
    pool_table = data.get("pool", {})
    if not isinstance(pool_table, dict) or set(pool_table) - {"assignment"}:
        raise _fail(source, "pool", "only the key 'assignment' is allowed")
    assignment = pool_table.get("assignment", "round_robin")
    if assignment not in ASSIGNMENTS:
        raise _fail(source, "pool.assignment", f"unknown policy {assignment!r} (allowed: {', '.join(ASSIGNMENTS)})")
    entries = data.get("operator")
    if not isinstance(entries, list) or not entries:
        raise _fail(source, "operator", "needs at least one [[operator]] table")
    entries = expand_populations(entries, source)
    operators: list[SimulatedOperator] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries):
        where = f"operator[{i}]"
        if not isinstance(entry, dict):
            raise _fail(source, where, "expected a table")
        extra = sorted(set(entry) - {"id", "noise", "response_steps", "approve", "robots", "description"})
        if extra:
            raise _fail(source, f"{where}.{extra[0]}", "unknown key")
        op_id = entry.get("id")
        if not isinstance(op_id, str) or not op_id.replace("_", "").isalnum() or not op_id.islower():
            raise _fail(source, f"{where}.id", "expected a lower-case id of letters, digits and _")
        if op_id in seen:
            raise _fail(source, f"{where}.id", f"duplicate id {op_id!r}")
        seen.add(op_id)
        where = f"operator {op_id}"
        noise = entry.get("noise", 0.05)
        if not isinstance(noise, int | float) or isinstance(noise, bool) or not 0 <= noise <= 1:
            raise _fail(source, f"{where}.noise", "expected a number in [0, 1]")
        steps = entry.get("response_steps", 1)
        if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
            raise _fail(source, f"{where}.response_steps", "expected an integer >= 0")
        robots = entry.get("robots", [])
        if not isinstance(robots, list) or not all(isinstance(r, int) and r >= 0 for r in robots):
            raise _fail(source, f"{where}.robots", "expected a list of robot numbers")
        rules_table = entry.get("approve", {})
        if not isinstance(rules_table, dict):
            raise _fail(source, f"{where}.approve", "expected a table of kind -> clauses")
        rules: dict[str, tuple[Clause, ...]] = {}
        for kind, clauses in rules_table.items():
            if kind not in KINDS:
                raise _fail(source, f"{where}.approve.{kind}", f"unknown obstacle kind (allowed: {', '.join(KINDS)})")
            if not isinstance(clauses, list):
                raise _fail(source, f"{where}.approve.{kind}", "expected a list of clauses")
            parsed: list[Clause] = []
            for j, clause in enumerate(clauses):
                cw = f"{where}.approve.{kind}[{j}]"
                if not isinstance(clause, dict) or not clause:
                    raise _fail(source, cw, "expected a non-empty table feature = [values]")
                items: dict[str, frozenset[str]] = {}
                for feat, values in clause.items():
                    if feat in campus.features[kind]:
                        allowed = campus.features[kind][feat]
                    elif feat in campus.features[GLOBAL]:
                        allowed = campus.features[GLOBAL][feat]
                    else:
                        raise _fail(source, f"{cw}.{feat}", f"unknown feature {feat!r} for {kind}s on {campus.name}")
                    if isinstance(values, str):
                        values = [values]
                    if not isinstance(values, list) or not values:
                        raise _fail(source, f"{cw}.{feat}", "expected a list of values")
                    for v in values:
                        if v not in allowed:
                            raise _fail(source, f"{cw}.{feat}", f"unknown value {v!r} (allowed: {list(allowed)})")
                    items[feat] = frozenset(values)
                parsed.append(MappingProxyType(items))
            rules[kind] = tuple(parsed)
        operators.append(
            SimulatedOperator(
                id=op_id,
                noise=float(noise),
                response_steps=steps,
                rules=MappingProxyType(rules),
                robots=tuple(robots),
            )
        )
    return OperatorPool(operators=tuple(operators), assignment=assignment, source=source)


def expand_populations(entries: Sequence[Any], source: str) -> list[Any]:
    """The ``[[operator]]`` tables with every ``count = N`` population written out as N operators.

    Raises:
        ConfigError: a bad ``count``, a bad noise range, or ``robots`` in a population.
    """
    out: list[Any] = []
    for i, entry in enumerate(entries):
        if not isinstance(entry, dict) or ("count" not in entry and not isinstance(entry.get("noise"), list)):
            out.append(entry)
            continue
        where = f"operator[{i}]"
        count = entry.get("count")
        if "count" not in entry:
            raise _fail(source, f"{where}.noise", "a noise range [low, high] needs count")
        if not isinstance(count, int) or isinstance(count, bool) or not 1 <= count <= 1000:
            raise _fail(source, f"{where}.count", "expected an integer from 1 to 1000")
        if "robots" in entry:
            raise _fail(source, f"{where}.robots", "not allowed with count (list that operator on its own)")
        noise = entry.get("noise", 0.05)
        if isinstance(noise, list):
            ok = len(noise) == 2 and all(isinstance(v, int | float) and not isinstance(v, bool) for v in noise)
            if not ok or not 0 <= noise[0] <= noise[1] <= 1:
                raise _fail(source, f"{where}.noise", "expected [low, high] with 0 <= low <= high <= 1")
            levels = np.linspace(float(noise[0]), float(noise[1]), count)
        else:
            levels = np.full(count, noise)
        base = entry.get("id")
        if not isinstance(base, str) or not base.replace("_", "").isalnum() or not base.islower():
            raise _fail(source, f"{where}.id", "expected a lower-case id of letters, digits and _")
        for j in range(count):
            member = {k: v for k, v in entry.items() if k != "count"}
            member["id"] = f"{base}_{j + 1}"
            member["noise"] = float(levels[j]) if isinstance(noise, list) else noise
            out.append(member)
    return out


def load_pool(name_or_path: str | Path, campus: Campus) -> OperatorPool:
    """Load a built-in pool (``paper``, ``default``) or a pool TOML file, validated against ``campus``."""
    data, source = read_toml(name_or_path, package="operators", folder=("data",), builtins=BUILTIN_POOLS, what="pool")
    return parse_pool(data, campus, source)


def true_feedback(
    operator: SimulatedOperator, complete_features: Sequence[Mapping[str, str]], actions: Sequence[str]
) -> np.ndarray:
    """The operator's exact P(yes) for each (features, action) pair (the same at levels 1 and 2)."""
    return np.array([operator.p_yes(a, f) for f, a in zip(complete_features, actions, strict=True)])
