"""Feature discovery: Algorithm 1 of the seed paper ("Improving Competence"), as pure functions.

One pass of :func:`discover`:

1. find the *indiscriminate* obstacle state-actions (:func:`indiscriminate_states`): at least ``m``
   feedback rows on the state's active-feature context (levels pooled) and, at level 1 or at level 2,
   no signal predicted with probability above ``1 - delta``; sample one uniformly;
2. split the feedback of its action into training and validation rows (:func:`split`, seeded);
3. score every inactive feature of the state's kind (global features included) and every pair of them
   by the *discrimination matrix* on the state's context rows of the training split
   (:func:`discrimination_scores`), and keep the top ``k``, and also the top ``k`` by how well they
   explain all of the action's training rows (leave-one-out accuracy, see below): on a small context a
   proxy's score and the cause's differ by noise, and a cut at ``k`` by score alone could keep the proxy
   and drop the cause (:func:`~multicas.discovery.ties.to_validate`);
4. train a profile on active + D for each, and the current profile (active features only) on the SAME
   training rows; compare their accuracies on the validation rows; take the best D*;
5. accept D* only if it gains at least ``alpha`` accuracy on the validation rows, the gain is significant
   (McNemar's exact one-sided test, :func:`sign_test`, at ``significance``, by default ``delta``, on the
   paired validation rows and, with ``evidence="all"`` (the default), on the training rows of the same
   scope each predicted by leave-one-out counts with and without D, so that every row counts once,
   predicted without itself), AND it turns no previously discriminate state indiscriminate
   (:func:`newly_indiscriminate`, which also guards contexts with fewer than ``m`` rows through a Beta
   posterior on their answers);
   :func:`apply` then adds it to the active features of the state's kind: a global feature found at
   crosswalks (the time of day) splits the states by its values, but only crosswalk contexts tell them
   apart; door contexts read it only once a door pass finds it too, so a cause of one kind does not
   fragment the answers of another (each door context into one per time of day, its exploration and
   credible bounds starting over on a third of the answers, for a feature no door answer depends on).

Ties (steps 3 and 5, and the parsimony rule) are never decided by the order in which a campus declares
its features (:mod:`multicas.discovery.ties`). In step 3, candidates with equal scores on the sampled
context are ordered by :func:`~multicas.discovery.scoring.loo_accuracy`, the leave-one-out accuracy on all
of the action's training rows given the active features, then by fewer values, then by the pass's seeded
draw. In step 5 (and when parsimony compares a pair with its features), candidates with equal validation
accuracy are ordered by their accuracy on all of the action's validation rows, then by the same
leave-one-out accuracy, then by fewer values, then by the same draw. One row must not decide between a
cause and a proxy: a step-3 leader that ties a rival (neither containing the other) on the sampled
context must beat it significantly on the action's other rows, or the pass waits for more answers
(:func:`~multicas.discovery.checks.undecided_tie`, ``tie_patience``; past the patience only while the two
group the action's rows differently and no row tells them apart); a rival beaten that way is ranked last in
step 5.

Nothing here names a campus feature: candidates, contexts and refinements are read off the campus's
feature spaces, so any campus file (and any global feature) works. Deviations from the reference implementation
(pyCAS) are deliberate: scoring uses the sampled state's context rows (not the
whole action data set), the split is seeded, the current profile never sees validation rows, and the
"no new indiscriminate states" check is implemented.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from multicas.campus import Campus
from multicas.discovery import ties
from multicas.discovery.checks import (
    _tables,
    binomial_tail,
    correct,
    indiscriminate_states,
    newly_indiscriminate,
    sign_test,
    split,
    undecided_tie,
)
from multicas.discovery.scoring import (
    _ordered,
    active_features,
    candidate_sets,
    discrimination_scores,
    loo_accuracy,
    loo_correct,
    rank_candidates,
)
from multicas.discovery.types import Candidate, DiscoveryResult, DiscoverySettings, ProfileFactory
from multicas.domain import DomainModel, FeatureSet, normalise_features
from multicas.feedback import KIND_OF_ACTION, FeedbackLog, FeedbackProfile, FeedbackTable, state_codes

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, eq=False)
class Evaluated:
    """A candidate trained and validated in steps 4 and 5.

    Attributes:
        candidate, score: the candidate and its discrimination score on the sampled context.
        accuracy: its validation accuracy on the rows the pass validates on.
        accuracy_all: its accuracy on all of the action's validation rows.
        explains: :func:`~multicas.discovery.scoring.loo_accuracy` on the action's training rows.
        values: its number of values (the product of its features' cardinalities).
        priority: the pass's seeded draw for it.
        proxy: it tied the step-3 leader on the sampled context and lost to it significantly on the
            action's other rows (:func:`multicas.discovery.checks.undecided_tie`); step 5 ranks it last.
        profile: the profile trained on active + candidate.
        right: per validation row, whether ``profile`` predicts the row's answer.
    """

    candidate: Candidate
    score: float
    accuracy: float
    accuracy_all: float
    explains: float
    values: int
    priority: float
    profile: FeedbackProfile
    right: np.ndarray
    proxy: bool = False


def validation_order(evaluated: Sequence[Evaluated]) -> list[int]:
    """Indices into ``evaluated``, best first (the rule of :mod:`multicas.discovery.ties`): proxies of the
    step-3 leader last, then validation accuracy, accuracy on all of the action's validation rows,
    leave-one-out accuracy on the training rows, fewer values, the seeded draw."""
    keys: list[ties.Key] = [
        [0.0 if e.proxy else 1.0 for e in evaluated],
        [e.accuracy for e in evaluated],
        [e.accuracy_all for e in evaluated],
        [e.explains for e in evaluated],
        [-float(e.values) for e in evaluated],
        [e.priority for e in evaluated],
    ]
    return ties.rank([e.candidate for e in evaluated], keys)


def _prefer_singles(
    evaluated: Sequence[Evaluated],
    evaluate: Callable[[Candidate], Evaluated],
    alpha: float,
    screen: Callable[[Candidate], Evaluated] | None = None,
) -> list[Evaluated]:
    """Drop a winning pair when one of its own features alone is within ``alpha`` of it (repeatedly).

    A pair is a cross product of two features; it should be added only if it explains the feedback clearly
    better (by the margin alpha that any discriminator must gain) than each of its features on its own.
    Otherwise a causal feature drags a correlated distractor in with it ("visibility+street"). The winner
    and the better of the pair's two features are chosen by :func:`validation_order`; singles that were
    not among the top k are trained and validated here (``evaluate``). With ``screen`` (a cheaper
    evaluation) the better single is chosen on the screen's evaluations, and only it is trained with
    ``evaluate`` (unless it is among ``evaluated``) to be compared with the pair.
    """
    out = list(evaluated)
    while True:
        best = out[validation_order(out)[0]]
        if len(best.candidate) < 2:
            return out
        known = {e.candidate: e for e in out}
        if screen is None:
            singles = [known.get((f,)) or evaluate((f,)) for f in best.candidate]
            single = singles[validation_order(singles)[0]]
        else:
            screened = [screen((f,)) for f in best.candidate]
            chosen = screened[validation_order(screened)[0]].candidate
            single = known.get(chosen) or evaluate(chosen)
        if single.accuracy < best.accuracy - alpha + 1e-12:
            return out
        out = [e for e in out if e.candidate not in (best.candidate, single.candidate)] + [single]


#: With a screen, a pass whose screened D* gains less than this share of alpha over the screened current
#: profile is rejected without training the profile itself. The GA2M is shrunk toward the same counts: on
#: the default runs' passes (seeds 0-2) its gain was below alpha wherever the screen's was, and more than
#: alpha / 2 above the screen's nowhere.
SCREEN_MARGIN = 0.5


def _screened_out(
    where: DiscoveryResult, best: Evaluated, right_current: np.ndarray, settings: DiscoverySettings
) -> DiscoveryResult | None:
    """``where`` rejected, when the screened D* ``best`` gains less than ``SCREEN_MARGIN * alpha`` (else None)."""
    accuracy_current = float(np.mean(right_current))
    gain = best.accuracy - accuracy_current
    if gain >= SCREEN_MARGIN * settings.alpha - 1e-12:
        return None
    b, c, p = sign_test(best.right, right_current)
    return replace(
        where,
        reason=f"{'+'.join(best.candidate)}: screened accuracy gain {gain:.3f} < {SCREEN_MARGIN:g} x alpha "
        f"{settings.alpha}",
        best=best.candidate,
        score=best.score,
        gain=gain,
        accuracy_current=accuracy_current,
        accuracy_new=best.accuracy,
        improved=b,
        worsened=c,
        p_value=p,
    )


def discover(
    log: FeedbackLog | Mapping[str, FeedbackTable],
    domain: DomainModel,
    profile_factory: ProfileFactory,
    rng: np.random.Generator,
    settings: DiscoverySettings | None = None,
    *,
    profiles: Mapping[str, FeedbackProfile] | None = None,
    sample_actions: Collection[str] | None = None,
    screen: ProfileFactory | None = None,
) -> DiscoveryResult:
    """One pass of Algorithm 1 (see the module docstring); never raises for empty or tiny data.

    Args:
        log: the feedback log (or its tables per action).
        domain: the current domain model (its active features are the active feature space).
        profile_factory: builds an unfitted profile (e.g. ``lambda: GA2MProfile(seed=7)``).
        rng: the pass's randomness (state sample, split and the draw that breaks remaining ties).
        settings: Algorithm 1's parameters (defaults: :class:`DiscoverySettings`).
        profiles: the current profiles per action, fitted on all rows with the active features, used to
            find indiscriminate states; an action without one (with >= m rows) gets one fitted here
            with ``profile_factory``.
        sample_actions: sample the indiscriminate state among these actions' states only (default all);
            the other actions' feedback still counts in every check.
        screen: a cheap profile (e.g. counts) that step 4 trains and validates the candidates with first
            (:func:`~multicas.discovery.ties.to_validate`), to choose among them; only the screen's best (its
            top k with ``try_all``), the singles the parsimony rule compares with it and the current profile
            are then trained with ``profile_factory``, and ``evaluated`` and step 5 use those; unless the
            screen's best gains less than :data:`SCREEN_MARGIN` x alpha over the screened current profile,
            which rejects the pass at once. None (the default) trains every candidate with ``profile_factory``.
    """
    settings = DiscoverySettings() if settings is None else settings
    tables = _tables(log)
    given = dict(profiles or {})
    profiles = {
        action: given[action]
        if action in given
        else profile_factory().fit(table, active_features(domain, KIND_OF_ACTION[action]))
        for action, table in tables.items()
        if len(table) >= settings.m or action in given
    }
    found = indiscriminate_states(domain, profiles, tables, settings)
    if sample_actions is not None:
        found = [(s, a) for s, a in found if a in sample_actions]
    if not found:
        return DiscoveryResult(accepted=False, reason=f"no indiscriminate state with >= {settings.m} feedback rows")
    state, action = found[int(rng.integers(len(found)))]
    kind = KIND_OF_ACTION[action]
    table = tables[action]
    # Every result from here on names the sampled state; later fields are filled in as they are known.
    where = DiscoveryResult(accepted=False, reason="", kind=kind, action=action, state=domain.states[state])
    cands = candidate_sets(domain, kind, settings.pairs)
    if not cands:
        return replace(where, reason=f"no inactive {kind} feature left")
    train, val_all = split(len(table), rng, settings.train_fraction)
    if train.size == 0 or val_all.size == 0:
        return replace(where, reason="too few rows to split")
    drawn = ties.draw(cands, rng)
    feats = active_features(domain, kind)
    here = state_codes(domain, feats, np.array([state]), kind)[0]
    feat_idx = table.column_indices(feats)
    ctx = train[(table.codes[train][:, feat_idx] == here).all(axis=1)]
    val_ctx = val_all[(table.codes[val_all][:, feat_idx] == here).all(axis=1)]
    on_context = settings.validate_on == "context" and len(val_ctx) >= settings.context_rows
    val = val_ctx if on_context else val_all
    explained: dict[Candidate, float] = {}

    def explains(group: Sequence[Candidate]) -> np.ndarray:
        missing = [d for d in group if d not in explained]
        if missing:
            explained.update(zip(missing, loo_accuracy(table, train, missing, feats).tolist(), strict=True))
        return np.array([explained[d] for d in group])

    def n_values(d: Candidate) -> int:
        return ties.n_values(table.cardinality, table.columns, d)

    ranked = rank_candidates(
        cands,
        discrimination_scores(table, ctx, cands),
        explains=lambda idx: explains([cands[int(i)] for i in idx]),
        values=[n_values(d) for d in cands],
        priority=ties.priorities(cands, drawn),
    )
    positive = [(d, s) for d, s in ranked if s > 0.0]
    top = ties.to_validate(positive, explains, settings.k)
    where = replace(where, candidates=tuple(ranked))
    if not top:
        return replace(where, reason="no candidate correlates with the feedback here")
    undecided, proxies = undecided_tie(table, train, feats, ranked, len(ctx) + len(val_ctx), settings)
    if undecided is not None:
        return replace(where, reason=undecided)
    train_table = table.subset(train)
    scores = dict(ranked)
    first = profile_factory if screen is None else screen
    current = profile_factory().fit(train_table, feats) if screen is None else None

    def evaluate(d: Candidate, make: ProfileFactory = first) -> Evaluated:
        prof = make().fit(train_table, _ordered(table.columns, (*feats, *d)))
        right = correct(prof, table, val)
        right_all = right if not on_context else correct(prof, table, val_all)
        return Evaluated(
            candidate=d,
            score=scores.get(d, 0.0),
            accuracy=float(np.mean(right)),
            accuracy_all=float(np.mean(right_all)),
            explains=float(explains([d])[0]),
            values=n_values(d),
            priority=float(ties.priorities([d], drawn)[0]),
            profile=prof,
            right=right,
            proxy=d in proxies,
        )

    evaluated = [evaluate(d) for d, _ in top]
    if current is None:  # the screen ranked the candidates; the profile itself decides about its choice
        order = validation_order(evaluated)
        chosen = [evaluated[i] for i in (order[: settings.k] if settings.try_all else order[:1])]
        screened = replace(
            where,
            evaluated=tuple((evaluated[i].candidate, evaluated[i].accuracy) for i in order),
            validated_on="context" if on_context else "action",
            validation_rows=len(val),
        )
        hopeless = _screened_out(screened, chosen[0], correct(first().fit(train_table, feats), table, val), settings)
        if hopeless is not None and not settings.try_all:
            return hopeless
        current = profile_factory().fit(train_table, feats)
        evaluated = [evaluate(e.candidate, profile_factory) for e in chosen]

    def full(d: Candidate) -> Evaluated:
        return evaluate(d, profile_factory)

    if settings.parsimony:
        evaluated = _prefer_singles(evaluated, full, settings.alpha, None if screen is None else evaluate)
    order = validation_order(evaluated)
    where = replace(
        where,
        evaluated=tuple((evaluated[i].candidate, evaluated[i].accuracy) for i in order),
        validated_on="context" if on_context else "action",
        validation_rows=len(val),
    )
    right_current = correct(current, table, val)
    acc_current = float(np.mean(right_current))
    # The training rows of the same scope as the validation rows, for the significance test's evidence.
    loo_rows = ctx if on_context else train
    rejected: list[DiscoveryResult] = []
    for i in order if settings.try_all else order[:1]:
        e = evaluated[i]
        d, name = e.candidate, "+".join(e.candidate)
        gain = e.accuracy - acc_current
        b, c, p = sign_test(e.right, right_current)
        held_out = 0
        if settings.evidence == "all":  # the training rows too, each judged by leave-one-out counts
            loo = loo_correct(table, loo_rows, [d, ()], feats)
            b_loo, c_loo, _ = sign_test(loo[0], loo[1])
            b, c, held_out = b + b_loo, c + c_loo, loo_rows.size
            p = binomial_tail(b, b + c)
        tested = f"{len(val)} validation rows" + (f" and {held_out} training rows held out" if held_out else "")
        scored = replace(
            where,
            best=d,
            score=e.score,
            gain=gain,
            accuracy_current=acc_current,
            accuracy_new=e.accuracy,
            improved=b,
            worsened=c,
            p_value=p,
        )
        if gain < settings.alpha - 1e-12:
            rejected.append(replace(scored, reason=f"{name}: accuracy gain {gain:.3f} < alpha {settings.alpha}"))
            break  # the remaining candidates have no higher accuracy
        if p > settings.level:
            rejected.append(
                replace(
                    scored,
                    reason=f"{name}: gain {gain:.3f} not significant ({b} rows better, {c} worse of {tested}: "
                    f"p = {p:.3g} > {settings.level})",
                )
            )
            continue
        broken = newly_indiscriminate(domain, tables[action], current, e.profile, settings)
        if broken.size:
            rejected.append(
                replace(
                    scored,
                    reason=f"{name}: would make {broken.size} discriminate state(s) indiscriminate",
                    broken=tuple(domain.states[int(s)] for s in broken),
                )
            )
            continue
        logger.info("discovery: add %s for %s (accuracy %.3f -> %.3f, p = %.3g)", d, action, acc_current, e.accuracy, p)
        return replace(
            scored,
            accepted=True,
            reason=f"{name}: accuracy {acc_current:.3f} -> {e.accuracy:.3f} on {len(val)} validation rows "
            f"({b} better, {c} worse of {tested}, p = {p:.3g})",
            features=d,
            feature_kinds=(kind,) * len(d),
        )
    logger.info("discovery: rejected (%s)", rejected[0].reason)
    return rejected[0]


def apply(active: FeatureSet, result: DiscoveryResult, campus: Campus | None = None) -> dict[str, tuple[str, ...]]:
    """The active features after ``result``: unchanged unless accepted, else with its features added (and
    its ``removed`` ones dropped from its kind).

    Every feature goes to ``active[key]`` for its key in ``result.feature_kinds`` (the sampled state's kind,
    global features included). With ``campus`` the result is validated and put in campus order
    (:func:`multicas.domain.normalise_features`).
    """
    out = {key: tuple(names) for key, names in active.items()}
    if result.accepted:
        for name, key in zip(result.features, result.feature_kinds, strict=True):
            if name not in out.get(key, ()):
                out[key] = (*out.get(key, ()), name)
        if result.removed and result.kind is not None:
            out[result.kind] = tuple(f for f in out.get(result.kind, ()) if f not in result.removed)
    if campus is not None:
        out = normalise_features(campus, out)
    return out
