"""Feature discovery: Algorithm 1 of the seed paper and the service that runs it for a fleet.

=====================  ============================================================================
module                 what
=====================  ============================================================================
``types``              :class:`DiscoverySettings`, the typed :class:`DiscoveryResult`, candidates
``scoring``            candidate discriminators, the discrimination matrix, the ranking of step 3
``ties``               the order-free rule that breaks ties between candidates
``checks``             indiscriminate states, the seeded split, accuracy, the significance of a gain,
                       "no new indiscriminate state" (posterior-guarded)
``algorithm``          one pass (:func:`discover`) and :func:`apply`: pure functions
``engine``             :class:`DiscoveryEngine`: Algorithm 1 after every episode, shared or per robot
``messages``           :class:`FeatureUpdate`, the step request and its replies
``core``               :class:`ServiceCore`: the service without a transport (store, step rule, cache)
``service``            :class:`DiscoveryService`: the service over Zenoh
``client``             :class:`DiscoveryClient` (ask for a step), :class:`FeatureSubscriber`
``cli``                ``multicas discovery``, the service as a process
=====================  ============================================================================

Importing this package loads the pure parts only; ``service``, ``client`` and ``cli`` import Zenoh.
"""

from __future__ import annotations

from multicas.discovery.algorithm import apply, discover
from multicas.discovery.checks import (
    accuracy,
    context_counts,
    credibly_ambiguous,
    indiscriminate_states,
    level_counts,
    newly_indiscriminate,
    sign_test,
    split,
)
from multicas.discovery.engine import DiscoveryEngine
from multicas.discovery.messages import FeatureUpdate
from multicas.discovery.scoring import (
    SIGNAL_COLUMNS,
    active_features,
    candidate_sets,
    discrimination_scores,
    inactive_features,
    loo_accuracy,
    rank_candidates,
    signal_index,
)
from multicas.discovery.types import Candidate, DiscoveryResult, DiscoverySettings, ProfileFactory

__all__ = [
    "SIGNAL_COLUMNS",
    "Candidate",
    "DiscoveryEngine",
    "DiscoveryResult",
    "DiscoverySettings",
    "FeatureUpdate",
    "ProfileFactory",
    "accuracy",
    "active_features",
    "apply",
    "candidate_sets",
    "context_counts",
    "credibly_ambiguous",
    "discover",
    "discrimination_scores",
    "inactive_features",
    "indiscriminate_states",
    "level_counts",
    "loo_accuracy",
    "newly_indiscriminate",
    "rank_candidates",
    "sign_test",
    "signal_index",
    "split",
]
