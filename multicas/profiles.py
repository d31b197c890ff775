"""Which feedback profile a run learns: the kinds a user can choose and a factory of fresh profiles."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from multicas.errors import ConfigError
from multicas.feedback import CountsProfile, FeedbackProfile
from multicas.operator_models import OperatorProfile, wrap_factory

if TYPE_CHECKING:
    from multicas.ga2m import GA2MSettings

#: The profile kinds: ``counts`` (Dirichlet counts over the active-feature context) and ``ga2m`` (an EBM).
PROFILES: tuple[str, ...] = ("counts", "ga2m")


def make_profile_factory(
    kind: str, seed: int, *, search: bool = False, operator_model: str = "pooled"
) -> Callable[[], FeedbackProfile]:
    """A factory of fresh feedback profiles of ``kind`` ("counts" or "ga2m").

    With ``operator_model`` ``per-operator`` or ``mixture`` each profile of ``kind`` is the pooled base of a
    :class:`multicas.operator_models.OperatorProfile` (who answered is modelled on top of it).

    With ``search`` each GA2M profile selects its hyperparameters once (a cross-validated grid search, as
    the paper did) when its data first reach the search threshold, and keeps them for every later refit;
    the robots' long-lived profiles use it with ``--ga2m-search``. Discovery fits a fresh profile per
    candidate and pass, so it compares candidates under the fast default hyperparameters instead (the same
    for every candidate).
    Each GA2M profile gets its own seed, counting up from ``seed``.

    Raises:
        ConfigError: for an unknown kind.
    """
    if kind == "counts":
        return wrap_factory(CountsProfile, operator_model)
    if kind != "ga2m":
        raise ConfigError(f"unknown feedback profile {kind!r} (allowed: {', '.join(PROFILES)})")
    from multicas.ga2m import GA2MSettings  # imported lazily: interpret takes a second to import

    return wrap_factory(_GA2MFactory(GA2MSettings(search=search), seed), operator_model)


def screen_for(kind: str) -> Callable[[], FeedbackProfile] | None:
    """The cheap profile discovery screens its candidates with before it trains a profile of ``kind`` for the
    best of them (:func:`multicas.discovery.algorithm.discover`): counts for ``ga2m`` (an EBM fit costs
    about a thousand times a count), None for ``counts`` (it is the cheap profile).
    """
    return CountsProfile if kind == "ga2m" else None


def carry_hyperparameters(source: FeedbackProfile, target: FeedbackProfile) -> bool:
    """Give ``target`` (unfitted) the hyperparameters a search chose for ``source``; returns whether it did.

    For the GA2M (under an operator model: its pooled base) whose search has run; ``target`` then skips its
    own search. Other profiles have no hyperparameters to carry.
    """
    from multicas.ga2m import GA2MProfile

    while isinstance(source, OperatorProfile) and isinstance(target, OperatorProfile):
        source, target = source.base, target.base
    if not (isinstance(source, GA2MProfile) and isinstance(target, GA2MProfile)):
        return False
    if source.params is None or target.params is not None:
        return False
    target.params = source.params
    return True


class _GA2MFactory:
    """Fresh GA2M profiles with seeds counting up from ``seed`` (a class, not a closure, so that a run's
    resume point can hold the factory and how many profiles it made)."""

    def __init__(self, settings: GA2MSettings, seed: int) -> None:
        self.settings = settings
        self.seed = seed
        self.made = 0

    def __call__(self) -> FeedbackProfile:
        from multicas.ga2m import GA2MProfile

        profile = GA2MProfile(settings=self.settings, seed=self.seed + self.made)
        self.made += 1
        return profile
