"""PettingZoo environments of multicas: the shared campus delivery env (``campus_delivery_v0``).

Importing this package registers the env with PettingZoo's registry, for both APIs::

    import envs, pettingzoo
    par = pettingzoo.make("parallel", "multicas/campus_delivery-v0", n_robots=3)
    aec = pettingzoo.make("aec", "multicas/campus_delivery-v0", n_robots=3)
"""

from __future__ import annotations

from pettingzoo import aec_registry, parallel_registry, register

from envs import campus_delivery_v0
from envs.campus_delivery_v0 import (
    ENV_ID,
    ApproveAll,
    CampusDeliveryEnv,
    decode_action,
    encode_action,
    env,
    parallel_env,
    raw_env,
    save_episode,
)


def _register() -> None:
    """Register both entry points once (PettingZoo warns when an id is registered twice)."""
    if ENV_ID not in parallel_registry:
        register("parallel", ENV_ID, entry_point="envs.campus_delivery_v0:parallel_env")
    if ENV_ID not in aec_registry:
        register("aec", ENV_ID, entry_point="envs.campus_delivery_v0:env")


_register()

__all__ = [
    "ENV_ID",
    "ApproveAll",
    "CampusDeliveryEnv",
    "campus_delivery_v0",
    "decode_action",
    "encode_action",
    "env",
    "parallel_env",
    "raw_env",
    "save_episode",
]
