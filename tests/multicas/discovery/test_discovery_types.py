"""Tests of multicas.discovery.types: the settings of Algorithm 1 are validated and derive their test level."""

from __future__ import annotations

from typing import Any

import pytest

from multicas.discovery import DiscoverySettings
from multicas.errors import ConfigError

#: One bad value per setting of Algorithm 1 (and of the significance test and the small-context guard).
BAD_SETTINGS: list[dict[str, Any]] = [
    {"m": 0},
    {"delta": 0.0},
    {"delta": 0.95},
    {"k": 0},
    {"alpha": 1.0},
    {"train_fraction": 1.0},
    {"significance": 0.5},
    {"significance": 0.0},
    {"min_validation_rows": 0},
    {"ambiguity_odds": 0.0},
]


@pytest.mark.parametrize("kwargs", BAD_SETTINGS, ids=lambda kw: ",".join(f"{k}={v}" for k, v in kw.items()))
def test_settings_are_validated(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ConfigError):
        DiscoverySettings(**kwargs)


def test_the_test_level_and_the_context_minimum_follow_delta() -> None:
    assert DiscoverySettings().level == 0.1
    assert DiscoverySettings().context_rows == 4  # 2^-4 = 0.0625 <= 0.1 < 2^-3
    assert DiscoverySettings(significance=0.05).context_rows == 5
    assert DiscoverySettings(delta=0.2).context_rows == 3
    assert DiscoverySettings(min_validation_rows=12).context_rows == 12
