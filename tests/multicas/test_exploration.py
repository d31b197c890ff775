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
from multicas.exploration import ExploreSettings, checked_hope, feedback_belief
from multicas.feedback import CountsProfile, FeedbackLog, FeedbackRecord
from multicas.types import OPEN, signal_for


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
    # The profile here is the counts themselves, so both sides of the model check are one Beta: the hope is
    # its upper bound (to the bisection's 1e-9).
    planned = scarce.for_planning(settings)[door, OPEN, 0]
    assert planned == pytest.approx(scarce.upper[door, OPEN, 0], abs=1e-8)
    assert planned > scarce.mean[door, OPEN, 0]
    assert plenty.for_planning(settings)[door, OPEN, 0] == plenty.mean[door, OPEN, 0]
    # Scarcity is per level: twelve level-1 answers say nothing about overrides at level 2, which stays
    # optimistic (or a robot asked at level 1 would never try level 2, and never learn it may act alone).
    planned = plenty.for_planning(settings)[door, OPEN, 1]
    assert planned == pytest.approx(plenty.upper[door, OPEN, 1], abs=1e-8)
    assert planned > plenty.mean[door, OPEN, 1]
    off = ExploreSettings(mode="off")
    assert np.array_equal(scarce.for_planning(off), scarce.mean)
    assert np.array_equal(scarce.for_gates(off), scarce.mean)


def _hope(mean: float, answers: tuple[int, int], yes: tuple[int, int], off_model: float = 0.5) -> np.ndarray:
    """The checked hope of one context whose profile predicts ``mean`` at both levels (counts prior 2)."""
    n, n_yes = np.array([answers], dtype=float), np.array([yes], dtype=float)
    q = (n_yes[:, ::-1] + 1.0) / (n[:, ::-1] + 2.0)  # the counts' back-off to the other level
    centre = (n_yes + 2.0 * q) / (n + 2.0)
    settings = ExploreSettings(mode="optimistic", off_model=off_model)
    return checked_hope(np.full((1, 2), mean), centre, n, n_yes, 2.0, settings)[0]


def _beta_upper(mean: float, strength: float, q: float = 0.9) -> float:
    return float(betaincinv(mean * strength, (1.0 - mean) * strength, q))


def test_optimism_is_checked_against_the_model() -> None:
    # A busy crosswalk refused three times at level 1 and once at level 2, which the model (pooling every
    # busy crosswalk) predicts at 0.04: the answers agree with it, so the hope moves toward the model's own
    # bound, about half the counts' (0.38 at level 2 after these four refusals).
    agree = _hope(0.04, (3, 1), (0, 0))
    counts_only = _hope(0.04, (3, 1), (0, 0), off_model=1.0)
    model_only = _hope(0.04, (3, 1), (0, 0), off_model=0.0)
    assert model_only[1] == pytest.approx(_beta_upper(0.04, 3.0))
    assert np.all(model_only < agree)
    assert np.all(agree < 0.55 * counts_only)
    assert np.all(_hope(0.04, (8, 4), (0, 0)) < 0.75 * agree)  # and keeps shrinking while they agree
    # Three approvals where the model predicts refusals (a feature or a pair it lacks): the answers
    # contradict it, and the hope is the counts' (to within a percent).
    contradict = _hope(0.04, (3, 0), (3, 0))
    assert contradict[0] == pytest.approx(_hope(0.04, (3, 0), (3, 0), off_model=1.0)[0], rel=0.01)
    assert contradict[0] > 0.9
    # A context never asked keeps half its weight on the uniform prior: still worth trying.
    assert np.all(_hope(0.04, (0, 0), (0, 0)) > 0.75)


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
        ({"off_model": 1.5}, "off_model"),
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
    # itself has two answers: the question's hope must still hope, or the robot never asks there again.
    domain = build_domain(tiny_campus)
    features = domain.active["door"]
    sure = CountsProfile().fit(_log(tiny_campus, [False] * 40).table("open"), features)
    settings = ExploreSettings(mode="optimistic")
    door = next(
        s for s in domain.obstacle_states if domain.obstacle_action[s] == OPEN and domain.features(s)["region"] == "b1"
    )

    def belief_after(answers: list[bool], explore: ExploreSettings = settings):
        own = CountsProfile().fit(_log(tiny_campus, answers).table("open"), features)
        return feedback_belief(domain, {"open": sure}, {"open": own}, explore)

    belief = belief_after([False, False])
    assert belief.mean[door, OPEN, 0] < 0.05
    assert belief.upper[door, OPEN, 0] < 0.2  # the bound around the sure estimate has no hope left
    assert belief.hopeful[door, OPEN, 0] > 0.5  # two refusals do not rule out approval
    assert belief.for_planning(settings)[door, OPEN, 0] == belief.hopeful[door, OPEN, 0]
    counts_only = belief_after([False, False], ExploreSettings(mode="optimistic", off_model=1.0))
    assert belief.hopeful[door, OPEN, 0] == counts_only.hopeful[door, OPEN, 0]  # the question's is unchecked
    # Supervision's hope is checked: the refusals agree with the model, so it is below the counts' alone;
    # two approvals where the model says no contradict it, and its hope is the counts' (to within a percent).
    assert belief.upper[door, OPEN, 1] < belief.hopeful[door, OPEN, 1] < counts_only.hopeful[door, OPEN, 1]
    approved = belief_after([True, True])
    approved_counts = belief_after([True, True], ExploreSettings(mode="optimistic", off_model=1.0))
    assert approved.hopeful[door, OPEN, 1] == pytest.approx(approved_counts.hopeful[door, OPEN, 1], rel=0.01)
    assert approved.hopeful[door, OPEN, 1] > 0.5
