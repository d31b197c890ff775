"""A robot's plan as an agent process sends it to the world, which scores it against the truth.

The truth-side scores (policy regret, level-optimality, the baselines) are computed by the world, which
holds the operators' truth for the metrics; an agent process only says what it plans. That keeps the
answer key out of the learning processes altogether, and it is cheaper: one world shares its truth
caches (chi and the baselines' values per goal) over every robot, where sixteen agent processes each
solved them again for their own robots.

A plan travels as its :class:`~multicas.competence.PlanPolicy`: the model's features, and three small
integers per model state (action, level, the level for the obstacle action, -1 for none) packed as bytes,
zlib-compressed (policies repeat a lot: 836 states of the large campus pack into a few hundred bytes),
base64 text. The decoder is total: any value gives a policy whose arrays are in range, or a
TransportError with a one-line reason (the world then writes that robot's scores as NaN).
"""

from __future__ import annotations

import base64
import binascii
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from multicas.competence import PlanPolicy
from multicas.errors import TransportError
from multicas.runtime.evaluation import PlanReport
from multicas.types import N_ACTIONS, N_LEVELS
from multicas.validation import MAX_FEATURES, clean_text, is_clean

#: The most states a sent plan may have (a campus far larger than any shipped one stays well below).
MAX_PLAN_STATES = 1 << 20


def encode_policy(policy: PlanPolicy) -> dict[str, Any]:
    """``policy`` as JSON values."""
    packed = np.concatenate([policy.action, policy.level, policy.obstacle_level]).astype(np.int8).tobytes()
    return {
        "active": {kind: list(names) for kind, names in policy.active.items()},
        "states": int(policy.action.size),
        "packed": base64.b64encode(zlib.compress(packed, 1)).decode("ascii"),
    }


def decode_policy(value: object, where: str) -> PlanPolicy:
    """The policy of :func:`encode_policy`'s output; TransportError naming ``where`` for anything else."""
    if not isinstance(value, dict):
        raise TransportError(f"{where}: a plan must be an object")
    active, states, packed = value.get("active"), value.get("states"), value.get("packed")
    if not isinstance(active, dict) or len(active) > MAX_FEATURES:
        raise TransportError(f"{where}: active must be an object of feature lists")
    features: dict[str, tuple[str, ...]] = {}
    for kind, names in active.items():
        if not isinstance(names, list) or len(names) > MAX_FEATURES:
            raise TransportError(f"{where}: active.{kind[:40]} must be a list of feature names")
        features[clean_text(kind, f"{where}: active")] = tuple(
            clean_text(n, f"{where}: active.{kind[:40]}") for n in names
        )
    if type(states) is not int or not 0 < states <= MAX_PLAN_STATES:
        raise TransportError(f"{where}: states must be an integer in 1..{MAX_PLAN_STATES}")
    if not isinstance(packed, str) or not packed.isascii():
        raise TransportError(f"{where}: packed must be base64 text")
    try:
        raw = zlib.decompressobj().decompress(base64.b64decode(packed, validate=True), 3 * states + 1)
    except (binascii.Error, zlib.error, ValueError) as err:
        raise TransportError(f"{where}: packed is not base64 of zlib data ({type(err).__name__})") from None
    if len(raw) != 3 * states:
        raise TransportError(f"{where}: packed holds {len(raw)} bytes, expected {3 * states}")
    action, level, obstacle = np.frombuffer(raw, dtype=np.int8).astype(np.int64).reshape(3, states)
    if action.min() < 0 or action.max() >= N_ACTIONS or level.min() < 0 or level.max() >= N_LEVELS:
        raise TransportError(f"{where}: an action or level out of range")
    if obstacle.min() < -1 or obstacle.max() >= N_LEVELS:
        raise TransportError(f"{where}: an obstacle level out of range")
    return PlanPolicy(features, action, level, obstacle)


def encode_report(report: PlanReport) -> dict[str, Any]:
    """A robot's start report as JSON values."""
    tasks = None
    if report.tasks is not None:
        tasks = [[int(goal[0]), int(goal[1]), encode_policy(p)] for goal, p in report.tasks.items()]
    return {
        "policy": encode_policy(report.policy),
        "expected_cost": report.expected_cost,
        "features": report.features,
        "tasks": tasks,
    }


def decode_report(value: object, where: str) -> PlanReport:
    """The report of :func:`encode_report`'s output; TransportError naming ``where`` for anything else."""
    if not isinstance(value, dict):
        raise TransportError(f"{where} must be an object")
    cost, features, tasks = value.get("expected_cost"), value.get("features"), value.get("tasks")
    if isinstance(cost, bool) or not isinstance(cost, int | float):
        raise TransportError(f"{where}.expected_cost must be a number")
    if not isinstance(features, str) or not is_clean(features):
        raise TransportError(f"{where}.features must be text")
    plans: dict[tuple[int, int], PlanPolicy] | None = None
    if tasks is not None:
        if not isinstance(tasks, list) or len(tasks) > 4096:
            raise TransportError(f"{where}.tasks must be a list of [row, col, plan]")
        plans = {}
        for item in tasks:
            if not isinstance(item, list) or len(item) != 3 or not all(type(x) is int for x in item[:2]):
                raise TransportError(f"{where}.tasks must be a list of [row, col, plan]")
            plans[(item[0], item[1])] = decode_policy(item[2], f"{where}.tasks")
    return PlanReport(decode_policy(value.get("policy"), f"{where}.policy"), float(cost), features, plans)


def reports_field(reports: Mapping[str, PlanReport]) -> dict[str, Any]:
    """The ``starts`` of an agent reply: each robot's report."""
    return {robot: encode_report(report) for robot, report in reports.items()}
