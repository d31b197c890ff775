"""Exploration against starvation: credible bounds on lambda, optimism where answers are scarce, gates."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import betaincinv

from multicas.agent import AgentSettings, CASAgent
from multicas.campus import Campus, load_campus
from multicas.discovery import DiscoveryEngine
from multicas.domain import build_domain
from multicas.errors import ConfigError
from multicas.exploration import ExploreSettings, feedback_belief
from multicas.feedback import (
    KIND_OF_ACTION,
    CountsProfile,
    FeedbackLog,
    FeedbackRecord,
    context_groups,
    feedback_array,
    state_codes,
)
from multicas.types import ACTION_INDEX, CROSS, OPEN, signal_for


def _log(campus: Campus, answers: list[bool]) -> FeedbackLog:
    """Level-1 answers at the tiny campus's b1 door (closed), in order."""
    log = FeedbackLog(campus)
    for i, yes in enumerate(answers):
        log.add(
            FeedbackRecord(
                record_id=f"r{i}",
                robot="robot_0",
                operator="op",
                episode=i,
                step=0,
                action="open",
                level=1,
                signal="approve" if yes else "disapprove",
                features={"region": "b1", "state": "closed", "size": "small", "mechanism": "push"},
            )
        )
    return log


def _belief(campus: Campus, answers: list[bool], settings: ExploreSettings):
    domain = build_domain(campus)
    log = _log(campus, answers)
    features = domain.active["door"]
    profiles = {"open": CountsProfile().fit(log.table("open"), features)} if answers else {}
    counts = {"open": CountsProfile().fit(log.table("open"), features)} if answers else {}
    belief = feedback_belief(domain, profiles, counts, settings)
    door = next(
        s for s in domain.obstacle_states if domain.obstacle_action[s] == OPEN and domain.features(s)["region"] == "b1"
    )
    return belief, int(door)


def test_bounds_contain_the_estimate_and_tighten_with_answers(tiny_campus: Campus) -> None:
    settings = ExploreSettings()
    widths = []
    for n in (0, 5, 40):
        belief, door = _belief(tiny_campus, [False] * n, settings)
        low, mean, high = (belief.lower[door, OPEN, 0], belief.mean[door, OPEN, 0], belief.upper[door, OPEN, 0])
        assert low <= mean <= high
        widths.append(high - low)
        assert belief.answers[door, OPEN].tolist() == [n, 0]  # n at level 1, none at level 2
    assert widths[0] > widths[1] > widths[2]


def test_optimism_only_while_answers_are_scarce(tiny_campus: Campus) -> None:
    settings = ExploreSettings(mode="optimistic", until=10)
    scarce, door = _belief(tiny_campus, [False] * 4, settings)
    plenty, _ = _belief(tiny_campus, [False] * 12, settings)
    assert scarce.for_planning(settings)[door, OPEN, 0] == scarce.upper[door, OPEN, 0] > scarce.mean[door, OPEN, 0]
    assert plenty.for_planning(settings)[door, OPEN, 0] == plenty.mean[door, OPEN, 0]
    # Scarcity is per level: twelve level-1 answers say nothing about overrides at level 2, which stays
    # optimistic (or a robot asked at level 1 would never try level 2, and never learn it may act alone).
    assert plenty.for_planning(settings)[door, OPEN, 1] == plenty.upper[door, OPEN, 1] > plenty.mean[door, OPEN, 1]
    off = ExploreSettings(mode="off")
    assert np.array_equal(scarce.for_planning(off), scarce.mean)
    assert np.array_equal(scarce.for_gates(off), scarce.mean)


def test_the_gates_read_the_cautious_side_of_the_bounds(tiny_campus: Campus) -> None:
    settings = ExploreSettings(mode="bounds")
    belief, door = _belief(tiny_campus, [False, False, False], settings)
    gates = belief.for_gates(settings)
    # Lowering to level 0 reads the upper bound of P(approve): three refusals are not enough to stop asking,
    assert belief.mean[door, OPEN, 0] < 0.25 < gates[door, OPEN, 0] == belief.upper[door, OPEN, 0]
    # raising to level 3 reads the lower bound of P(no override).
    assert gates[door, OPEN, 1] == belief.lower[door, OPEN, 1]
    assert np.array_equal(belief.for_planning(settings), belief.mean)  # no optimism in this mode


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mode": "sometimes"}, "--explore"),
        ({"credibility": 1.0}, "credibility"),
        ({"until": -1}, "until"),
        ({"shared_by": 0}, "shared_by"),
        ({"shared_by": 2.0}, "shared_by"),
    ],
)
def test_bad_explore_settings_are_clear_errors(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ExploreSettings(**kwargs)  # type: ignore[arg-type]


def _starving_start(mode: str, seed: int, episodes: int = 20) -> tuple[int, list[tuple[str, ...]]]:
    """A robot whose first answers at every door region are ten refusals, then an operator who approves
    push doors (half of each region's doors: the region hides the mechanism). Each episode the robot meets
    8 random closed doors and asks wherever its plan's level for ``open`` is 1 or 2; a shared engine runs
    Algorithm 1 after every episode. Returns the answers given after the start and the features added."""
    campus = load_campus("small")
    settings = AgentSettings(explore=ExploreSettings(mode=mode))
    agent = CASAgent(
        "robot_0", 0, campus, profile_factory=CountsProfile, rng=np.random.default_rng(seed), settings=settings
    )
    engine = DiscoveryEngine(campus, CountsProfile, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 100)
    doors = [at for at, obstacle in campus.obstacles.items() if obstacle.kind == "door"]
    context = {"time_of_day": "morning"}
    count = iter(range(1_000_000))

    def record(at: tuple[int, int], level: int, yes: bool, episode: int) -> FeedbackRecord:
        features = {**campus.obstacles[at].features, "state": "closed", **context}
        return FeedbackRecord(
            record_id=f"r{next(count)}",
            robot="robot_0",
            operator="op",
            episode=episode,
            step=0,
            action="open",
            level=level,
            signal=signal_for(level, yes).value,
            features=features,
        )

    start = []
    for region in ("b1", "b2"):
        mine = [at for at in doors if campus.obstacles[at].features["region"] == region]
        start += [record(mine[i % len(mine)], 1, False, 0) for i in range(10)]
    agent.log.extend(start)
    engine.on_step(0, start)
    agent.end_episode()
    asked, added = 0, []
    for episode in range(1, episodes):
        agent.begin_episode(episode, (*campus.offices["b"], -1, ""), campus.offices["a"], context)
        assert agent.current_plan is not None
        answers = []
        for i in rng.permutation(len(doors))[:8]:
            at = doors[int(i)]
            state = agent.domain.state_at(*at, 1, "closed", context)
            level = int(np.argmin(agent.current_plan.q[state, OPEN, :]))
            if level in (1, 2):
                answers.append(record(at, level, campus.obstacles[at].features["mechanism"] == "push", episode))
        agent.log.extend(answers)
        asked += len(answers)
        agent.end_episode()
        update = engine.on_step(episode, answers)
        if update is not None:
            agent.set_active_features(update.active, update.version)
            added.append(update.added)
    return asked, added


@pytest.mark.parametrize("seed", [0, 1])
def test_a_starving_start_still_leads_to_discovery(seed: int) -> None:
    # On point estimates ten refusals make every door look hopeless: kappa drops to {0} and nobody is asked again.
    asked, added = _starving_start("off", seed)
    assert asked == 0
    assert added == []
    # Optimism where answers are scarce keeps asking until the contexts can be judged, and the missing
    # feature (the door mechanism) is found.
    asked, added = _starving_start("optimistic", seed)
    assert asked > 30
    assert ("mechanism",) in added


def test_optimism_reads_the_context_s_own_answers_not_the_model_s_extrapolation(tiny_campus: Campus) -> None:
    # A profile sure that the door refuses (it learned from forty refusals elsewhere, say) while the context
    # itself has two answers: optimism must still hope, or the robot never asks there again.
    domain = build_domain(tiny_campus)
    features = domain.active["door"]
    sure = CountsProfile().fit(_log(tiny_campus, [False] * 40).table("open"), features)
    own = CountsProfile().fit(_log(tiny_campus, [False] * 2).table("open"), features)
    settings = ExploreSettings(mode="optimistic")
    belief = feedback_belief(domain, {"open": sure}, {"open": own}, settings)
    door = next(
        s for s in domain.obstacle_states if domain.obstacle_action[s] == OPEN and domain.features(s)["region"] == "b1"
    )
    assert belief.mean[door, OPEN, 0] < 0.05
    assert belief.upper[door, OPEN, 0] < 0.2  # the bound around the sure estimate has no hope left
    assert belief.hopeful[door, OPEN, 0] > 0.5  # two refusals do not rule out approval
    assert belief.for_planning(settings)[door, OPEN, 0] == belief.hopeful[door, OPEN, 0]


def _random_log(campus: Campus, domain, seed: int, n: int = 300) -> FeedbackLog:
    """``n`` seeded answers at random obstacle states of ``domain``, at levels 1 and 2."""
    rng = np.random.default_rng(seed)
    log = FeedbackLog(campus)
    action_of = {OPEN: "open", CROSS: "cross"}
    for i, s in enumerate(rng.choice(domain.obstacle_states, size=n)):
        level = int(rng.integers(1, 3))
        log.add(
            FeedbackRecord(
                record_id=f"r{i}",
                robot="robot_0",
                operator="op",
                episode=0,
                step=i,
                action=action_of[int(domain.obstacle_action[s])],
                level=level,
                signal=signal_for(level, bool(rng.random() < 0.6)).value,
                features=domain.features(int(s)),
            )
        )
    return log


def _belief_state_by_state(domain, profiles, counts, settings: ExploreSettings) -> dict[str, np.ndarray]:
    """The belief of :func:`feedback_belief` computed one state at a time (the definition it must match)."""
    shape = (domain.n_states, len(ACTION_INDEX), 2)
    out = {name: np.ones(shape) for name in ("mean", "lower", "upper", "hopeful")}
    out["answers"] = np.zeros(shape)

    def quantile(mean: float, strength: float, q: float) -> float:
        m = min(max(mean, 1e-9), 1.0 - 1e-9)
        return float(betaincinv(m * strength, (1.0 - m) * strength, q))

    for action, kind in KIND_OF_ACTION.items():
        a = ACTION_INDEX[action]
        profile, counted = profiles.get(action), counts.get(action)
        for s in np.flatnonzero(domain.obstacle_action == a):
            for slot, level in ((0, 1), (1, 2)):
                lv = np.array([level])
                mean = 0.5
                if profile is not None:
                    mean = float(profile.predict_yes(state_codes(domain, profile.features, [s], kind), lv)[0])
                seen, centre, prior = 0.0, 0.5, CountsProfile().prior_strength
                if counted is not None:
                    codes = state_codes(domain, counted.features, [s], kind)
                    seen = float(counted.level_counts(codes, lv)[0])
                    centre, prior = float(counted.predict_yes(codes, lv)[0]), counted.prior_strength
                out["mean"][s, a, slot], out["answers"][s, a, slot] = mean, seen
                out["lower"][s, a, slot] = quantile(mean, seen + prior, 1.0 - settings.raise_credibility)
                out["upper"][s, a, slot] = quantile(mean, seen + prior, settings.credibility)
                out["hopeful"][s, a, slot] = quantile(centre, seen + prior, settings.credibility)
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_the_belief_computed_per_context_is_the_belief_state_by_state(reference_campus: Campus, seed: int) -> None:
    # The belief is computed once per context of the features the profile and the counts read, then spread to
    # the states: it must be, float for float, what computing every state on its own gives, also when the
    # counts read more features than the profile (a profile over a subset) and for an action with no profile.
    domain = build_domain(reference_campus)
    log = _random_log(reference_campus, domain, seed)
    door = domain.active["door"]
    profiles = {"open": CountsProfile().fit(log.table("open"), door[:2])}
    counts = {
        "open": CountsProfile().fit(log.table("open"), door),
        "cross": CountsProfile().fit(log.table("cross"), domain.active["crosswalk"]),
    }
    settings = ExploreSettings()
    belief = feedback_belief(domain, profiles, counts, settings)
    expected = _belief_state_by_state(domain, profiles, counts, settings)
    for name, want in expected.items():
        assert np.array_equal(getattr(belief, name), want), name
    # the lambda the planner reads is the same per state too
    assert np.array_equal(feedback_array(domain, profiles), expected["mean"])


def test_context_groups_partition_an_action_s_states_by_their_codes(reference_campus: Campus) -> None:
    domain = build_domain(reference_campus)
    features = domain.active["door"][:2]
    groups = context_groups(domain, "open", features)
    assert np.array_equal(groups.states, np.flatnonzero(domain.obstacle_action == OPEN))
    codes = state_codes(domain, features, groups.states, "door")
    assert np.array_equal(groups.contexts[groups.of_state], codes)  # each state's row holds its codes
    assert len(np.unique(groups.contexts, axis=0)) == len(groups.contexts) < len(groups.states)
    assert context_groups(domain, "open", features) is groups  # once per domain, action and features
    assert not groups.contexts.flags.writeable
    whole = context_groups(domain, "open", ())
    assert len(whole.contexts) == 1  # no feature: one context holds every state
    assert not whole.of_state.any()
    with pytest.raises(ConfigError, match="not an active door feature"):
        context_groups(domain, "open", ("no_such_feature",))
