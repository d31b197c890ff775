"""Exploration against starvation: what a robot believes about its feedback, and how sure it is.

A CAS only learns where it asks. The paper's convergence argument assumes that no state-action is
starved, but the CAS itself decides where it asks: once kappa drops to level 0 (the human does it and
gives no signal) or rises to level 3 (nobody is asked), or once the plan prefers another route or level,
a context stops receiving answers. Moving kappa on point estimates makes this happen after a handful of
answers: three refusals at a door region look like P(approve) = 0.2, kappa drops to {0}, and the region
is never asked about again, so Algorithm 1 never gets the ``m`` answers it needs to see that the region
hides a missing feature.

The remedy here is Bayesian and has one knob for confidence and one for effort:

* **Credible-bound gates** (modes ``bounds``, ``optimistic`` and ``directed``). The kappa update moves to level 0 only
  when the *upper* credible bound of P(approve) is at or below the lowering gate, and to level 3 only when
  the *lower* credible bound of P(no override) is at or above the raising gate: the robot stops asking
  only where it is sure, and never acts alone on a lucky streak.
* **Optimism where answers are scarce** (mode ``optimistic``). While a level of a context has fewer than
  ``until`` answers (Algorithm 1's ``m`` by default), the planner uses the upper credible bound of P(yes)
  from that context's own answers (:attr:`FeedbackBelief.hopeful`) instead of the estimate: asking there
  looks as good as it plausibly is, so the robot keeps asking until the level holds enough answers to be
  judged, and then stops being optimistic. This is optimism in the face of uncertainty with a hard cap:
  at most ``until`` answers per context and level are bought by exploration, which bounds what
  exploration costs the humans (the signals are reported with every result).

* **Directed asking** (mode ``directed``, the default). Optimism changes what a question looks like, but
  not whether the robot ever faces one: at a crosswalk in light traffic, waiting for an empty street is
  about as cheap as asking to cross, so a robot that plans optimistically still waits, and the contexts
  it waits in never get the answers that would show which of them the human approves (or the ``m``
  answers that would show a missing feature behind their mixed answers). So, on top of ``optimistic``:
  when the robot stands at an obstacle whose context has fewer than ``until`` answers at level 1, level 1
  is allowed and not refused there this episode, and asking costs at most ``ask_margin`` more than the
  plan's best action (Q under the optimistic lambda; the default margin is the price of one question,
  rho at level 1), it asks at level 1 instead of what the plan picked. An approval lets it act (the
  obstacle action was nearly as good anyway); a refusal bans the question for the episode, so it is asked
  once per visit, and at most ``until`` times per context: the same hard cap on what exploration costs the
  humans. The obstacle actions the plan would never consider (far costlier than its choice, or at kappa
  0) are never asked about, nor are those whose kappa has reached level 3: the raising gate passed on
  their level-2 answers, so the robot knows it may act alone there, and a level-1 answer would change no
  level it uses (it would only tax the human and the robot's level-optimality).

  An answer to a robot of a fleet that shares its competence (``--competence shared``) teaches every
  robot of the fleet, so the margin is per robot it teaches (``shared_by``): a fleet of 8 may pay up to 8
  questions' worth more than its plan for one answer that each of the 8 would otherwise have to buy itself.
  Without it a fleet starves as one robot does, only sooner: 8 robots whose first seven pooled answers at
  crosswalks in light traffic were refusals (all at low visibility) priced a question there at about five
  times a wait, stopped asking at episode 7, and never had the answers that show visibility. The cap is
  still ``until`` answers per context, now counted over the fleet.

The bounds come from a Beta posterior per context and level: mean = the profile's estimate (GA2M or
counts), strength = the answers seen in that context at that level plus the counts prior. With mode
``off`` the robot plans and gates on the estimate alone, as in the paper.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.special import betaincinv

from multicas.domain import DomainModel
from multicas.errors import ConfigError
from multicas.feedback import KIND_OF_ACTION, CountsProfile, FeedbackProfile, context_groups
from multicas.types import ACTION_INDEX

EXPLORE_MODES: tuple[str, ...] = ("off", "bounds", "optimistic", "directed")


@dataclass(frozen=True, slots=True, kw_only=True)
class ExploreSettings:
    """How a robot explores (see the module docstring).

    Attributes:
        mode: ``off`` (the paper: point estimates), ``bounds`` (credible-bound gates), ``optimistic``
            (credible-bound gates, and the upper bound for planning while a context has few answers) or
            ``directed`` (``optimistic``, and asking at an obstacle whose context has few answers).
        credibility: the one-sided credibility of the upper bounds (0.9: the 90% posterior quantile), which
            the lowering gate and optimistic planning read. Lowering to level 0 ends the answers in a
            context for good (the human does the action and says nothing), and a context that mixes
            approvals and refusals because a feature is missing must keep being asked until discovery has
            its ``m`` answers, so this one is strict.
        raise_credibility: the one-sided credibility of the lower bound the raising gate reads (0.75: the
            25% quantile). Raising needs P(no override) >= 0.95 where a consistent human with 5% noise sits
            at 0.975: at 0.9 credibility a context needs about 80 answers with two noisy overrides before
            level 3 unlocks, at 0.75 about 40, while a context at 0.9 (where level 3 is forbidden) still
            needs over 80 answers without an override to pass falsely. These counts hold for a mean taken
            from the context's own answers; the mean is the profile's, and a GA2M whose EBM prior sits near
            its clip (0.98) makes the Beta J-shaped: after 3 approvals its 25% quantile is above 0.999, so a
            confident profile can unlock level 3 on a short streak (seen in the default run; a stricter
            bound there cost more than it saved, see the README).
        until: a level of a context with fewer answers than this is planned optimistically (and, with
            ``directed``, a context with fewer level-1 answers is asked about).
        ask_margin: ``directed``: how much more than the plan's best action a question may cost, in cost
            units, per robot its answer teaches; None = rho at level 1 (the price of one question).
        shared_by: how many robots learn from each answer this robot receives: 1 for a robot that learns
            from its own answers, the fleet's size under shared competence.
    """

    mode: str = "directed"
    credibility: float = 0.9
    raise_credibility: float = 0.75
    until: int = 30
    ask_margin: float | None = None
    shared_by: int = 1

    def __post_init__(self) -> None:
        if self.mode not in EXPLORE_MODES:
            raise ConfigError(f"--explore must be one of {', '.join(EXPLORE_MODES)}, got {self.mode!r}")
        for name in ("credibility", "raise_credibility"):
            if not 0.5 <= getattr(self, name) < 1.0:
                raise ConfigError(f"explore {name} must lie in [0.5, 1), got {getattr(self, name)!r}")
        if isinstance(self.until, bool) or not isinstance(self.until, int) or self.until < 0:
            raise ConfigError(f"explore until must be an integer >= 0, got {self.until!r}")
        if self.ask_margin is not None and not self.ask_margin >= 0:
            raise ConfigError(f"explore ask_margin must be >= 0, got {self.ask_margin!r}")
        if isinstance(self.shared_by, bool) or not isinstance(self.shared_by, int) or self.shared_by < 1:
            raise ConfigError(f"explore shared_by must be an integer >= 1, got {self.shared_by!r}")


@dataclass(frozen=True, slots=True)
class FeedbackBelief:
    """A robot's belief about lambda on its own model: every array has shape (n_states, N_ACTIONS, 2).

    Slot 0 is P(approve | level 1), slot 1 is P(no override | level 2); state-actions nobody weighs in
    on have 1 everywhere.

    Attributes:
        mean: the profile's estimate.
        lower, upper: the one-sided credible bounds around it (at ``raise_credibility`` and ``credibility``).
        hopeful: what optimism plans with while answers are scarce: the upper credible bound (at
            ``credibility``) of the context's own answers (the counts posterior), not of the profile's
            estimate. A GA2M that extrapolates 0.03 to a context asked twice is a Beta with its mass
            piled at 0 even at strength 4 (upper bound 0.1), so optimism about it vanished before the
            context had the answers to show that it differs (a crosswalk in light traffic with high
            visibility, where the other light-traffic answers were refusals).
        answers: answers seen on each state's context at each level (slot 0: level 1, slot 1: level 2),
            shape (n_states, N_ACTIONS, 2).
    """

    mean: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    answers: np.ndarray
    hopeful: np.ndarray

    def for_planning(self, settings: ExploreSettings) -> np.ndarray:
        """What the planner uses: the estimate, or (``optimistic``, ``directed``) the hopeful bound where a
        level's answers are scarce (never below the estimate).

        Scarcity is per level: a context asked 200 times at level 1 and 7 times at level 2 is still
        optimistic about level 2, or the robot would keep asking at level 1 (cheaper on the estimate of 7
        noisy answers) and never gather the level-2 answers that raising to level 3 needs.
        """
        if settings.mode not in ("optimistic", "directed"):
            return self.mean
        return np.where(self.answers < settings.until, np.maximum(self.hopeful, self.mean), self.mean)

    def for_gates(self, settings: ExploreSettings) -> np.ndarray:
        """What the kappa gates compare: slot 0 for lowering to level 0, slot 1 for raising to level 3.

        With mode ``off`` the estimate; otherwise the upper bound of P(approve) and the lower bound of
        P(no override).
        """
        if settings.mode == "off":
            return self.mean
        return np.stack([self.upper[..., 0], self.lower[..., 1]], axis=-1)


def _beta_quantile(mean: np.ndarray, strength: np.ndarray, q: float) -> np.ndarray:
    """The ``q`` quantile of Beta(mean * strength, (1 - mean) * strength), elementwise (the inverse incomplete
    beta is the dearest part of a belief: :func:`feedback_belief` calls it once per context, not per state)."""
    m = np.clip(mean, 1e-9, 1.0 - 1e-9)
    return betaincinv(m * strength, (1.0 - m) * strength, q)


def _beta_bounds(mean: np.ndarray, strength: np.ndarray, low: float, high: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided credible bounds of Beta(mean * strength, (1 - mean) * strength): the lower one at
    credibility ``low``, the upper one at credibility ``high``."""
    return _beta_quantile(mean, strength, 1.0 - low), _beta_quantile(mean, strength, high)


def feedback_belief(
    domain: DomainModel,
    profiles: Mapping[str, FeedbackProfile],
    counts: Mapping[str, CountsProfile],
    settings: ExploreSettings,
) -> FeedbackBelief:
    """The belief of a robot whose profiles are ``profiles`` and whose answers are counted in ``counts``.

    ``counts`` holds, per obstacle action, a :class:`~multicas.feedback.CountsProfile` fitted on the same
    rows and features as the profile; an action without one has seen no answer (strength = the prior).
    Everything is computed once per context of the features the profile and the counts read
    (:func:`~multicas.feedback.context_groups`) and spread to its states: the same numbers as state by state.
    """
    n_states = domain.n_states
    mean = np.ones((n_states, len(ACTION_INDEX), 2))
    lower, upper, hopeful = mean.copy(), mean.copy(), mean.copy()
    answers = np.zeros(mean.shape)
    for action in KIND_OF_ACTION:
        a = ACTION_INDEX[action]
        profile, counted = profiles.get(action), counts.get(action)
        read = () if profile is None else tuple(profile.features)
        counted_features = () if counted is None else tuple(counted.features)
        added = tuple(f for f in counted_features if f not in read)
        read += added
        groups = context_groups(domain, action, read)
        if groups.states.size == 0:
            continue
        states, of_state, n = groups.states, groups.of_state, len(groups.contexts)
        own = groups.contexts[:, : len(read) - len(added)]  # the profile's features come first in ``read``
        counted_codes = groups.contexts[:, [read.index(f) for f in counted_features]]
        prior = CountsProfile().prior_strength if counted is None else counted.prior_strength
        for slot, level in ((0, 1), (1, 2)):
            levels = np.full(n, level)
            estimate = np.full(n, 0.5) if profile is None else profile.predict_yes(own, levels)
            if counted is None:
                seen, centre = np.zeros(n), np.full(n, 0.5)
            else:
                seen = counted.level_counts(counted_codes, levels)
                centre = counted.predict_yes(counted_codes, levels)
            low, high = _beta_bounds(estimate, seen + prior, settings.raise_credibility, settings.credibility)
            mean[states, a, slot] = estimate[of_state]
            answers[states, a, slot] = seen[of_state]
            lower[states, a, slot], upper[states, a, slot] = low[of_state], high[of_state]
            hopeful[states, a, slot] = _beta_quantile(centre, seen + prior, settings.credibility)[of_state]
    return FeedbackBelief(mean=mean, lower=lower, upper=upper, answers=answers, hopeful=hopeful)
