"""Which feedback profile a run learns: the kinds a user can choose and a factory of fresh profiles."""

from __future__ import annotations

from collections.abc import Callable

from multicas.errors import ConfigError
from multicas.feedback import CountsProfile, FeedbackProfile
from multicas.operator_models import wrap_factory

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
    the robots' long-lived profiles use it. Discovery fits a fresh profile per candidate and pass, so it
    compares candidates under the fast default hyperparameters instead (the same for every candidate).
    Each GA2M profile gets its own seed, counting up from ``seed``.

    Raises:
        ConfigError: for an unknown kind.
    """
    if kind == "counts":
        return wrap_factory(CountsProfile, operator_model)
    if kind != "ga2m":
        raise ConfigError(f"unknown feedback profile {kind!r} (allowed: {', '.join(PROFILES)})")
    from multicas.ga2m import GA2MProfile, GA2MSettings  # imported lazily: interpret takes a second to import

    settings = GA2MSettings(search=search)
    counter = iter(range(1_000_000))
    return wrap_factory(lambda: GA2MProfile(settings=settings, seed=seed + next(counter)), operator_model)
