"""Tests of one pass of Algorithm 1 (multicas.discovery.algorithm): order-free ties and significant gains."""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pytest
from campus_files import campus_from_text

import multicas
from multicas.campus import Campus
from multicas.discovery import (
    DiscoveryResult,
    DiscoverySettings,
    active_features,
    apply,
    discover,
    indiscriminate_states,
    split,
)
from multicas.discovery.checks import redundant_features
from multicas.domain import build_domain, complete_features
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackProfile, FeedbackRecord, FeedbackTable
from multicas.ga2m import GA2MProfile
from multicas.types import ACTION_INDEX, signal_for
from operators.pool import SimulatedOperator, load_pool

SMALL = Path(multicas.__file__).parent / "data" / "campuses" / "small.toml"


def counts() -> CountsProfile:
    return CountsProfile()


def ga2m() -> GA2MProfile:
    return GA2MProfile(seed=11)


def swap_declarations(text: str, kind: str, first: str, second: str) -> str:
    """``text`` with the declarations of two features of ``[features.<kind>]`` swapped."""
    start = text.index(f"[features.{kind}]")
    end = text.index("\n[", start + 1)
    section = text[start:end]
    a = re.search(rf"^{first} = .*$", section, re.MULTILINE)
    b = re.search(rf"^{second} = .*$", section, re.MULTILINE)
    assert a is not None
    assert b is not None
    swapped = section.replace(a.group(0), "\0").replace(b.group(0), a.group(0)).replace("\0", b.group(0))
    return text[:start] + swapped + text[end:]


def door_records(
    campus: Campus,
    answer: Callable[[Mapping[str, str], int, np.random.Generator], bool],
    n: int,
    rng: np.random.Generator,
    weights: Mapping[tuple[int, int], float] | None = None,
) -> list[FeedbackRecord]:
    """Feedback at door states of the complete-feature domain (by cell weight), levels 1 and 2 uniformly."""
    domain = build_domain(campus, complete_features(campus))
    states = np.flatnonzero(domain.obstacle_action == ACTION_INDEX["open"])
    w = np.array([(weights or {}).get(domain.states[s][1:3], 1.0) for s in states])
    out = []
    for step, s in enumerate(rng.choice(states, size=n, p=w / w.sum())):
        features = domain.features(int(s))
        level = int(rng.integers(1, 3))
        out.append(
            FeedbackRecord(
                record_id=f"rec-{step}",
                robot="r0",
                operator="o",
                episode=0,
                step=step,
                action="open",
                level=level,
                signal=signal_for(level, answer(features, level, rng)).value,
                features=features,
            )
        )
    return out


def operator_answer(operator: SimulatedOperator) -> Callable[[Mapping[str, str], int, np.random.Generator], bool]:
    return lambda features, level, rng: operator.answer("open", level, features, rng).is_yes


# -- ties are never decided by declaration order ---------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_swapping_two_feature_declarations_discovers_the_same_feature(tmp_path: Path, seed: int) -> None:
    """Door size and colour map one-to-one in building b1 of the small campus; the human uses size."""
    text = SMALL.read_text(encoding="utf-8")
    campuses = [
        campus_from_text(tmp_path, text, "given.toml"),
        campus_from_text(tmp_path, swap_declarations(text, "door", "size", "color"), "swapped.toml"),
    ]
    assert campuses[1].kind_features("door").index("color") < campuses[1].kind_features("door").index("size")
    operator = load_pool("paper", campuses[0]).operators[0]
    records = door_records(campuses[0], operator_answer(operator), 1500, np.random.default_rng(seed))
    found = []
    for campus in campuses:
        log = FeedbackLog(campus)
        log.extend(records)
        domain = build_domain(campus, {**campus.active, "door": ("region", "mechanism", "state")})
        result = discover(log, domain, counts, np.random.default_rng(100 + seed), DiscoverySettings(k=3))
        assert result.accepted, result.reason
        found.append((set(result.features), result.state))
    assert found[0] == found[1]
    assert found[0][0] == {"size"}


def test_swapping_declarations_with_ga2m_profiles(tmp_path: Path) -> None:
    text = SMALL.read_text(encoding="utf-8")
    features = []
    for name, campus_text in (("given", text), ("swapped", swap_declarations(text, "door", "size", "color"))):
        campus = campus_from_text(tmp_path, campus_text, f"{name}.toml")
        operator = load_pool("paper", campus).operators[0]
        log = FeedbackLog(campus)
        log.extend(
            door_records(
                campus_from_text(tmp_path, text, "base.toml"), operator_answer(operator), 1200, np.random.default_rng(3)
            )
        )
        domain = build_domain(campus, {**campus.active, "door": ("region", "mechanism", "state")})
        result = discover(log, domain, ga2m, np.random.default_rng(4), DiscoverySettings(k=1))
        assert result.accepted, result.reason
        features.append(result.features)
    assert features == [("size",), ("size",)]


def proxy_campus_text(proxy_first: bool) -> str:
    """r1: the proxy y equals the cause x on every door. r2: y differs from x (the x-off door has y on)."""
    features = {"region": '["r1", "r2"]', "y": '["on", "off"]', "x": '["on", "off"]', "state": '["closed", "open"]'}
    order = ["region", "y", "x", "state"] if proxy_first else ["region", "x", "y", "state"]
    doors = [("r1", v, v) for v in ("on", "on", "off", "off")]
    doors += [("r2", "on", "on")] * 7 + [("r2", "on", "off"), ("r2", "off", "on")]  # (region, x, y)
    width = 2 * len(doors) + 1
    lines = ['name = "proxy"', "grid = '''"]
    lines += [" ".join(["a"] + ["."] * (width - 2) + ["b"])]
    lines += [" ".join("D" if c % 2 else "X" for c in range(width)), " ".join(["."] * width), "'''"]
    lines += ["[features.door]", *(f"{f} = {features[f]}" for f in order)]
    lines += ["[features.crosswalk]", 'region = ["r1"]', 'traffic = ["empty", "light", "busy"]']
    lines += ["[active]", 'door = ["region", "state"]', 'crosswalk = ["region", "traffic"]']
    for i, (region, x, y) in enumerate(doors):
        lines += ["[[obstacle]]", f"at = [1, {2 * i + 1}]", f'region = "{region}"', f'x = "{x}"', f'y = "{y}"']
    return "\n".join(lines) + "\n"


#: The r2 door whose x is off (its y is on): rare, so that r2 stays discriminate (> 90% yes).
PROXY_WEIGHTS = {(1, 1 + 2 * 12): 0.3}


@pytest.mark.parametrize("proxy_first", [True, False])
@pytest.mark.parametrize("k", [1, 3])
def test_a_proxy_that_fails_in_another_region_loses_to_the_cause(tmp_path: Path, proxy_first: bool, k: int) -> None:
    campus = campus_from_text(tmp_path, proxy_campus_text(proxy_first), "proxy.toml")
    log = FeedbackLog(campus)
    human = lambda features, level, rng: features["x"] == "on"  # noqa: E731
    log.extend(door_records(campus, human, 3000, np.random.default_rng(1), PROXY_WEIGHTS))
    domain = build_domain(campus)
    result = discover(log, domain, counts, np.random.default_rng(2), DiscoverySettings(k=k))
    assert result.state is not None
    assert domain.features(domain.index[result.state])["region"] == "r1"
    scores = dict(result.candidates)
    assert scores[("x",)] == pytest.approx(scores[("y",)])  # indistinguishable on the sampled context
    assert result.accepted, result.reason
    assert result.features == ("x",)


#: The two r2 doors where the proxy y differs from the cause x (x on / y off, x off / y on).
R2_DISAGREE = ((1, 1 + 2 * 11), (1, 1 + 2 * 12))


def test_a_tie_the_other_contexts_cannot_break_yet_waits_for_answers(tmp_path: Path) -> None:
    campus = campus_from_text(tmp_path, proxy_campus_text(True), "proxy.toml")
    human = lambda features, level, rng: features["x"] == "on"  # noqa: E731
    domain = build_domain(campus)
    # No answers yet where x and y disagree: nothing tells the cause from the proxy, so no row may decide.
    log = FeedbackLog(campus)
    log.extend(door_records(campus, human, 200, np.random.default_rng(1), dict.fromkeys(R2_DISAGREE, 0.0)))
    waiting = discover(log, domain, counts, np.random.default_rng(2), DiscoverySettings())
    assert not waiting.accepted
    assert "do not tell them apart yet" in waiting.reason
    # Answers at the door where they disagree decide it for the cause.
    log = FeedbackLog(campus)
    log.extend(door_records(campus, human, 200, np.random.default_rng(1), {R2_DISAGREE[1]: 3.0}))
    decided = discover(log, domain, counts, np.random.default_rng(2), DiscoverySettings())
    assert decided.accepted, decided.reason
    assert decided.features == ("x",)
    # Patience is bounded: past tie_patience * m context rows the tie rule decides without them.
    log = FeedbackLog(campus)
    log.extend(door_records(campus, human, 200, np.random.default_rng(1), dict.fromkeys(R2_DISAGREE, 0.0)))
    impatient = discover(log, domain, counts, np.random.default_rng(2), DiscoverySettings(tie_patience=0.0))
    assert impatient.accepted, impatient.reason
    assert set(impatient.features) in ({"x"}, {"y"})


def test_a_tie_answers_could_still_break_waits_past_its_patience(tmp_path: Path) -> None:
    campus = campus_from_text(tmp_path, proxy_campus_text(True), "proxy.toml")
    human = lambda features, level, rng: features["x"] == "on"  # noqa: E731
    domain = build_domain(campus)
    # Answers at the r2 door where x is on and y off: the two candidates group the action's rows differently
    # there, but both predict its answers (yes) right, so no row tells them apart. The robots do reach doors
    # where they differ, so answers that decide it can still come: the pass waits, whatever its patience.
    log = FeedbackLog(campus)
    log.extend(door_records(campus, human, 200, np.random.default_rng(1), {R2_DISAGREE[0]: 3.0, R2_DISAGREE[1]: 0.0}))
    waiting = discover(log, domain, counts, np.random.default_rng(2), DiscoverySettings(tie_patience=0.0))
    assert not waiting.accepted
    assert "0 rows for the first, 0 for the second" in waiting.reason
    # A few answers at the other door tell them apart (for the cause), not yet significantly: past its
    # patience the tie rule then decides, for the cause here, as it does where they group every row alike.
    log.extend(door_records(campus, human, 400, np.random.default_rng(3), {R2_DISAGREE[1]: 0.4}))
    decided = discover(log, domain, counts, np.random.default_rng(2), DiscoverySettings(tie_patience=0.0))
    assert decided.accepted, decided.reason
    assert decided.features == ("x",)


def test_fully_duplicated_features_are_chosen_by_the_seeded_draw(tmp_path: Path) -> None:
    def text(order: Sequence[str]) -> str:
        base = proxy_campus_text(True).replace('x = "off"\ny = "on"', 'x = "off"\ny = "off"')
        base = base.replace('x = "on"\ny = "off"', 'x = "on"\ny = "on"')  # now y = x on every door
        return swap_declarations(base, "door", "y", "x") if order[0] == "x" else base

    chosen: dict[int, list[tuple[str, ...]]] = {}
    for order in (("y", "x"), ("x", "y")):
        campus = campus_from_text(tmp_path, text(order), "".join(order) + ".toml")
        log = FeedbackLog(campus)
        log.extend(door_records(campus, lambda f, level, rng: f["x"] == "on", 1200, np.random.default_rng(5)))
        for seed in range(8):
            result = discover(log, build_domain(campus), counts, np.random.default_rng(seed), DiscoverySettings(k=3))
            assert result.accepted, result.reason
            chosen.setdefault(seed, []).append(result.features)
    assert all(a == b for a, b in chosen.values())  # the same seed, the same choice, in either order
    assert {a for a, _ in chosen.values()} == {("x",), ("y",)}  # and the seed, not the order, decides


# -- a gain must be significant --------------------------------------------------------------------

ONE_DOOR = """
name = "one"
grid = '''
a D b
'''
[features.door]
region = ["b1"]
z = ["a", "b"]
state = ["closed", "open"]
[features.crosswalk]
region = ["r1"]
traffic = ["empty", "light", "busy"]
[active]
door = ["region", "state"]
crosswalk = ["region", "traffic"]
[[obstacle]]
at = [0, 1]
region = "b1"
z = "a"
"""


def rare_value_table(campus: Campus, seed: int, flipped: int, trained: int = 3) -> FeedbackTable:
    """80 closed-door rows, z = "a" 55% yes; z = "b" rows are all "no": ``trained`` in training, ``flipped`` in
    validation.

    The current profile predicts yes everywhere, the profile with z predicts no for z = "b" only, so exactly
    ``flipped`` validation rows change (from wrong to right). The split is the one :func:`discover` draws with
    ``seed`` (one state sample, then the split).
    """
    n = 80
    domain = build_domain(campus)

    def build(train_b: np.ndarray, val_b: np.ndarray) -> FeedbackTable:
        rows = []
        for i in range(n):
            z = "b" if i in train_b or i in val_b else "a"
            yes = z == "a" and i % 20 < 11
            features = {"region": "b1", "z": z, "state": "closed"}
            level = 1  # level 2 stays unseen, so its prediction backs off to the context's
            rows.append(
                FeedbackRecord(
                    record_id=f"{seed}-{flipped}-{i}",
                    robot="r0",
                    operator="o",
                    episode=0,
                    step=i,
                    action="open",
                    level=level,
                    signal=signal_for(level, yes).value,
                    features=features,
                )
            )
        fresh = FeedbackLog(campus)
        fresh.extend(rows)
        return fresh.table("open")

    draft = build(np.arange(0), np.arange(0))
    profiles: dict[str, FeedbackProfile] = {"open": counts().fit(draft, active_features(domain, "door"))}
    found = indiscriminate_states(domain, profiles, {"open": draft}, DiscoverySettings())
    rng = np.random.default_rng(seed)
    rng.integers(len(found))
    train, val = split(n, rng, 0.75)
    return build(train[:trained], val[:flipped])


@pytest.mark.parametrize("seed", range(3))
def test_a_gain_of_one_validation_row_is_not_accepted(tmp_path: Path, seed: int) -> None:
    campus = campus_from_text(tmp_path, ONE_DOOR, "one.toml")
    # One row of 20 is a gain of 0.05: alpha alone would accept it. The test on the validation rows alone:
    settings = DiscoverySettings(alpha=0.05, evidence="holdout")
    table = rare_value_table(campus, seed, flipped=1)
    result = discover({"open": table}, build_domain(campus), counts, np.random.default_rng(seed), settings)
    assert result.best == ("z",)
    assert (result.improved, result.worsened, result.validation_rows) == (1, 0, 20)
    assert result.gain == pytest.approx(0.05)
    assert result.p_value == 0.5
    assert not result.accepted
    assert "not significant" in result.reason
    # Four rows of gain (and none lost) are significant at delta = 0.1: p = 1/16.
    table = rare_value_table(campus, seed, flipped=4)
    result = discover({"open": table}, build_domain(campus), counts, np.random.default_rng(seed), settings)
    assert (result.improved, result.worsened) == (4, 0)
    assert result.p_value == 0.0625
    assert result.accepted, result.reason
    assert result.features == ("z",)


@pytest.mark.parametrize("seed", range(3))
def test_the_gain_test_counts_every_row_once_held_out(tmp_path: Path, seed: int) -> None:
    """``evidence="all"``: the training rows count too, each judged by leave-one-out counts, so the
    evidence is every row predicted without itself; one row of evidence in all is still not accepted."""
    campus = campus_from_text(tmp_path, ONE_DOOR, "one.toml")
    settings = DiscoverySettings(alpha=0.05)
    assert settings.evidence == "all"
    # One z = "b" row in training: held out, no other z = "b" row predicts it (it backs off to the context,
    # as the current profile does), so only the validation row tells the profiles apart.
    table = rare_value_table(campus, seed, flipped=1, trained=1)
    result = discover({"open": table}, build_domain(campus), counts, np.random.default_rng(seed), settings)
    assert result.best == ("z",)
    assert (result.improved, result.worsened, result.p_value) == (1, 0, 0.5)
    assert not result.accepted
    assert "of 20 validation rows and 60 training rows held out" in result.reason
    # Three training rows and one validation row: four rows, each predicted right without itself only with z.
    table = rare_value_table(campus, seed, flipped=1, trained=3)
    result = discover({"open": table}, build_domain(campus), counts, np.random.default_rng(seed), settings)
    assert (result.improved, result.worsened, result.p_value) == (4, 0, 0.0625)
    assert result.validation_rows == 20
    assert result.accepted, result.reason


# -- discovery can be undone: a proxy goes once the cause is in --------------------------------------


def test_a_proxy_accepted_first_is_redundant_once_the_cause_is_in(tmp_path: Path) -> None:
    campus = campus_from_text(tmp_path, proxy_campus_text(True), "proxy.toml")
    log = FeedbackLog(campus)
    human = lambda features, level, rng: features["x"] == "on"  # noqa: E731
    log.extend(door_records(campus, human, 3000, np.random.default_rng(1), {R2_DISAGREE[1]: 3.0}))
    table = log.table("open")
    # y came first (it matched x on the first region), x just now: y explains nothing x does not.
    assert redundant_features(table, ("region", "x", "y", "state"), ["y"]) == ("y",)
    # The other way round the cause stays: without x the doors where y differs from it are mispredicted.
    assert redundant_features(table, ("region", "x", "y", "state"), ["x"]) == ()
    # A feature the answers need is never dropped, whatever else came later.
    both = lambda features, level, rng: features["x"] == "on" and features["y"] == "on"  # noqa: E731
    log = FeedbackLog(campus)
    log.extend(door_records(campus, both, 3000, np.random.default_rng(1), dict.fromkeys(R2_DISAGREE, 3.0)))
    assert redundant_features(log.table("open"), ("region", "x", "y", "state"), ["y"]) == ()


def test_apply_drops_what_an_accepted_result_makes_redundant(tmp_path: Path) -> None:
    campus = campus_from_text(tmp_path, proxy_campus_text(True), "proxy.toml")
    active = {"door": ("region", "y", "state"), "crosswalk": ("region", "traffic"), "global": ()}
    result = DiscoveryResult(
        accepted=True, reason="", features=("x",), feature_kinds=("door",), kind="door", removed=("y",)
    )
    after = apply(active, result, campus)
    assert after["door"] == ("region", "x", "state")
    assert after["crosswalk"] == ("region", "traffic")
    # A result that is not accepted changes nothing, whatever it names.
    assert apply(active, DiscoveryResult(accepted=False, reason="", removed=("y",)), campus)["door"] == active["door"]
