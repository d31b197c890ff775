"""Discovery aware of who answered: disagreement between operators is not a missing state feature.

Answers that look inconsistent in a context can have two causes: a state feature the robot lacks (the
humans' rule depends on something it does not sense), or *different people* answering (each consistent,
but not with each other). Only the first is fixed by adding a feature; the second is explained by who
answered, which the records name. So with an operator model other than ``pooled``, one pass of
Algorithm 1 works on what is inconsistent **within** a group of operators:

* the groups, per obstacle action: each operator on its own (``per-operator``), or the operators of one
  latent type (``mixture``: :func:`multicas.mixture.select_types` on the action's cells over the active
  features, each operator in its most likely type; one type = everyone together);
* step 1 looks for indiscriminate states inside each group's rows (a counts profile of the group on the
  active features, at least ``m`` of the group's rows in the context); a context whose inconsistency the
  grouping explains has none. One (group, state) pair is sampled uniformly;
* the rest of the pass (:func:`multicas.discovery.algorithm.discover`) runs on that group's rows only, so
  a candidate is scored, trained and validated against the answers of operators who answer alike, and the
  "no new indiscriminate states" check judges that group's rows; a candidate is in this way tested in
  interaction with the type;
* an accepted feature *explains* its group, and every other group of the action whose leave-one-out
  accuracy it improves significantly (McNemar's exact one-sided test on the paired leave-one-out
  predictions of the group's rows, at the pass's significance level): :attr:`DiscoveryResult.explains`.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import replace

import numpy as np

from multicas.discovery.algorithm import discover
from multicas.discovery.checks import indiscriminate_states, sign_test
from multicas.discovery.scoring import active_features, cell_keys
from multicas.discovery.types import DiscoveryResult, DiscoverySettings, ProfileFactory
from multicas.domain import DomainModel
from multicas.feedback import KIND_OF_ACTION, CountsProfile, FeedbackTable
from multicas.mixture import TypeChoice
from multicas.operator_models import table_cells

#: A group of operators: its label and its operator ids.
Group = tuple[str, tuple[str, ...]]


def operator_groups(
    table: FeedbackTable, features: Sequence[str], model: str, choice: TypeChoice | None = None
) -> list[Group]:
    """The groups of operators of one action (see the module docstring), in a canonical order.

    ``choice`` keeps the mixture's choice of K between passes (a fresh one chooses anew).
    """
    if len(table) == 0:
        return []
    cells = table_cells(table, features)
    if model == "per-operator":
        return [(o, (o,)) for o in cells.operators]
    if model != "mixture":
        return [("all", cells.operators)]
    choice = choice or TypeChoice()
    key = (table.action, tuple(features))
    mix = choice.select(key, cells.operator, cells.cell, table.yes, len(cells.operators), len(cells.keys))
    labels = mix.labels()
    out: list[Group] = []
    for t in range(mix.k):
        members = tuple(o for o, lab in zip(cells.operators, labels, strict=True) if lab == t)
        if members:
            out.append((f"t{t}", members))
    return out


def describe(group: Group, model: str) -> str:
    """``op_a`` (per operator) or ``t0=op_a+op_b`` (a type)."""
    label, members = group
    return members[0] if model == "per-operator" else f"{label}={'+'.join(members)}"


def _rows_of(table: FeedbackTable, operators: Sequence[str]) -> np.ndarray:
    return np.flatnonzero(np.isin(np.asarray(table.operator, dtype=str), list(operators)))


def loo_correct(table: FeedbackTable, features: Sequence[str]) -> np.ndarray:
    """Per row: is its answer the majority of the OTHER rows of its cell (``features`` x level; yes on a tie)?"""
    if len(table) == 0:
        return np.zeros(0, dtype=bool)
    keys = cell_keys(table, features) * 3 + table.level.astype(np.int64)
    _, inverse = np.unique(keys, return_inverse=True)
    yes = table.yes
    n_yes = np.bincount(inverse, weights=yes.astype(float))
    n_all = np.bincount(inverse).astype(float)
    others_yes = n_yes[inverse] - yes
    others_no = n_all[inverse] - n_yes[inverse] - ~yes
    return np.asarray((others_yes >= others_no) == yes, dtype=bool)


def grouped_discover(
    tables: Mapping[str, FeedbackTable],
    domain: DomainModel,
    profile_factory: ProfileFactory,
    rng: np.random.Generator,
    settings: DiscoverySettings,
    model: str,
    choice: TypeChoice | None = None,
    sample_actions: Collection[str] | None = None,
    screen: ProfileFactory | None = None,
) -> DiscoveryResult:
    """One pass of Algorithm 1 within a group of operators (see the module docstring); ``choice`` keeps the
    mixture's choice of K between passes; the (group, state) pair is sampled among ``sample_actions``' states
    only (default all); ``screen`` is :func:`~multicas.discovery.algorithm.discover`'s."""
    groups: dict[str, list[Group]] = {}
    pairs: list[tuple[str, Group]] = []
    for action, table in tables.items():
        if len(table) < settings.m:
            continue
        feats = active_features(domain, KIND_OF_ACTION[action])
        groups[action] = operator_groups(table, feats, model, choice)
        for group in groups[action]:
            sub = table.subset(_rows_of(table, group[1]))
            if len(sub) < settings.m:
                continue
            profile = CountsProfile().fit(sub, feats)
            found = indiscriminate_states(domain, {action: profile}, {action: sub}, settings)
            if sample_actions is None or action in sample_actions:
                pairs.extend((action, group) for _ in found)
    if not pairs:
        return DiscoveryResult(
            accepted=False,
            reason=f"no indiscriminate state with >= {settings.m} feedback rows within a group of operators",
        )
    action, group = pairs[int(rng.integers(len(pairs)))]
    mine = {a: t.subset(_rows_of(t, group[1])) for a, t in tables.items()}
    counted = {a: CountsProfile().fit(t, active_features(domain, KIND_OF_ACTION[a])) for a, t in mine.items() if len(t)}
    result = discover(
        mine, domain, profile_factory, rng, settings, profiles=counted, sample_actions=(action,), screen=screen
    )
    if not result.accepted:
        return result
    feats = active_features(domain, KIND_OF_ACTION[action])
    explains = [describe(group, model)]
    for other in groups[action]:
        if other == group:
            continue
        sub = tables[action].subset(_rows_of(tables[action], other[1]))
        _, _, p = sign_test(loo_correct(sub, (*feats, *result.features)), loo_correct(sub, feats))
        if p <= settings.level:
            explains.append(describe(other, model))
    return replace(result, explains=tuple(explains))
