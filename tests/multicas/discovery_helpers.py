"""Campuses written in the tests, simulated feedback over their obstacle states and small feedback tables, shared
by the tests of feature discovery (multicas.discovery)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from campus_files import campus_from_text

from multicas.campus import Campus
from multicas.domain import DomainModel, build_domain, complete_features
from multicas.feedback import CountsProfile, FeedbackRecord, FeedbackTable
from multicas.ga2m import GA2MProfile
from multicas.types import ACTION_INDEX, OBSTACLE_ACTION
from operators.pool import SimulatedOperator, load_pool


def _toml_list(values: Sequence[str]) -> str:
    return "[" + ", ".join(f'"{v}"' for v in values) + "]"


def campus_toml(
    *,
    door_features: Mapping[str, Sequence[str]],
    doors: Sequence[Mapping[str, str]],
    crosswalk_features: Mapping[str, Sequence[str]] | None = None,
    crosswalks: Sequence[Mapping[str, str]] = (),
    global_features: Mapping[str, Sequence[str]] | None = None,
    active_door: Sequence[str] = ("region", "state"),
    active_crosswalk: Sequence[str] = ("region", "traffic"),
) -> str:
    """A small campus file: offices in row 0, doors in row 1, crosswalks in row 3 (odd columns)."""
    crosswalk_features = crosswalk_features or {"region": ["r1"], "traffic": ["empty", "light", "busy"]}
    width = 2 * max(len(doors), len(crosswalks), 1) + 1
    door_row = ["D" if c % 2 == 1 and c // 2 < len(doors) else "X" for c in range(width)]
    cross_row = ["C" if c % 2 == 1 and c // 2 < len(crosswalks) else "X" for c in range(width)]
    grid = [["a"] + ["."] * (width - 2) + ["b"], door_row, ["."] * width, cross_row, ["."] * width]
    lines = ['name = "probe"', "grid = '''", *(" ".join(r) for r in grid), "'''", "[features.door]"]
    lines += [f"{k} = {_toml_list(v)}" for k, v in door_features.items()]
    lines.append("[features.crosswalk]")
    lines += [f"{k} = {_toml_list(v)}" for k, v in crosswalk_features.items()]
    if global_features:
        lines.append("[features.global]")
        lines += [f"{k} = {_toml_list(v)}" for k, v in global_features.items()]
    lines += ["[active]", f"door = {_toml_list(active_door)}", f"crosswalk = {_toml_list(active_crosswalk)}"]
    for row, obstacles in ((1, doors), (3, crosswalks)):
        for i, values in enumerate(obstacles):
            lines += ["[[obstacle]]", f"at = [{row}, {2 * i + 1}]"]
            lines += [f'{k} = "{v}"' for k, v in values.items()]
    return "\n".join(lines) + "\n"


def records_over_states(
    campus: Campus,
    operator: SimulatedOperator,
    n: int,
    rng: np.random.Generator,
    *,
    kind: str = "door",
    weights: Mapping[tuple[int, int], float] | None = None,
) -> list[FeedbackRecord]:
    """Feedback records at the obstacle states of ``kind`` of the complete-feature domain.

    States are drawn uniformly (or by the weight of their cell), levels uniformly from {1, 2}; the
    answers come from ``operator``.
    """
    domain = build_domain(campus, complete_features(campus))
    action = OBSTACLE_ACTION[kind]
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX[action])
    w = np.ones(len(states))
    if weights is not None:
        w = np.array([weights.get(domain.states[s][1:3], 1.0) for s in states])
    picks = rng.choice(states, size=n, p=w / w.sum())
    out = []
    for step, s in enumerate(picks):
        features = domain.features(int(s))
        level = int(rng.integers(1, 3))
        signal = operator.answer(action, level, features, rng)
        out.append(
            FeedbackRecord(
                record_id=FeedbackRecord.new_id("test", "r0", 0, step),
                robot="r0",
                operator=operator.id,
                episode=0,
                step=step,
                action=action,
                level=level,
                signal=signal.value,
                features=features,
            )
        )
    return out


def rule_operator(
    tmp_path: Path, campus: Campus, approve_door: str = "", approve_crosswalk: str = "", noise: float = 0.05
) -> SimulatedOperator:
    """An operator from a pool TOML written in the test (rules as TOML inline-array text)."""
    text = f'[[operator]]\nid = "op_test"\nnoise = {noise}\n[operator.approve]\n'
    if approve_door:
        text += f"door = {approve_door}\n"
    if approve_crosswalk:
        text += f"crosswalk = {approve_crosswalk}\n"
    path = tmp_path / "pool.toml"
    path.write_text(text, encoding="utf-8")
    return load_pool(path, campus).operators[0]


def ga2m_factory() -> GA2MProfile:
    return GA2MProfile(seed=11)


def counts_factory() -> CountsProfile:
    return CountsProfile()


def table_of(
    columns: Sequence[str],
    cardinality: Sequence[int],
    rows: Sequence[tuple[int, ...]],
    level: Sequence[int],
    yes: Sequence[bool],
    action: str = "open",
) -> FeedbackTable:
    n = len(rows)
    return FeedbackTable(
        action=action,
        columns=tuple(columns),
        cardinality=tuple(cardinality),
        codes=np.array(rows, dtype=np.int16).reshape(n, len(columns)),
        level=np.array(level, dtype=np.int8),
        yes=np.array(yes, dtype=bool),
        robot=np.array(["r"] * n, dtype=object),
        operator=np.array(["o"] * n, dtype=object),
        episode=np.zeros(n, dtype=np.int64),
    )


def region_trap_campus(tmp_path: Path) -> tuple[Campus, SimulatedOperator, dict[tuple[int, int], float]]:
    """Region A: alpha decides and beta equals alpha (a perfect tie); region B: gamma decides.

    In B the rare gamma-off door B0 and one gamma-on door B1 are the only beta-off doors, so refining B by
    beta creates a 50/50 context, while alpha (independent of gamma in B) keeps both halves > 90% yes.
    Among single features the tie in A goes to beta whatever the declaration order: given the active
    features, beta predicts the training rows slightly better than alpha (leave-one-out), as its B0/B1
    context gets part of B0's answers right.
    """
    doors = [{"region": "A", "beta": v, "alpha": v, "gamma": "on"} for v in ("on", "on", "off", "off")] + [
        {
            "region": "B",
            "beta": "off" if i < 2 else "on",
            "alpha": "off" if i < 12 else "on",
            "gamma": "off" if i == 0 else "on",
        }
        for i in range(20)
    ]
    campus = campus_from_text(
        tmp_path,
        campus_toml(
            door_features={
                "region": ["A", "B"],
                "beta": ["on", "off"],
                "alpha": ["on", "off"],
                "gamma": ["on", "off"],
                "state": ["closed", "open"],
            },
            doors=doors,
        ),
    )
    operator = rule_operator(
        tmp_path,
        campus,
        approve_door='[{ region = ["A"], alpha = ["on"] }, { region = ["B"], gamma = ["on"] }]',
        noise=0.0,
    )
    # Cells: A doors at columns 1, 3, 5, 7; B0 at column 9, B1 at 11. A holds half the rows, B0 and B1 3% of B.
    weights = {(1, 2 * i + 1): 1.0 / 4 for i in range(4)}
    weights.update({(1, 9): 0.03, (1, 11): 0.03})
    weights.update({(1, 2 * i + 1): 0.94 / 18 for i in range(6, 24)})
    return campus, operator, weights


#: The cells of B0 and B1, the only doors whose refined (region B, beta off) context is 50/50.
BETA_OFF_B_CELLS = {(1, 9), (1, 11)}


def states_at(domain: DomainModel, cells: set[tuple[int, int]]) -> list[int]:
    return [int(s) for s in np.flatnonzero(domain.obstacle_action >= 0) if domain.states[s][1:3] in cells]
