"""Implementation of the campus delivery env: the world, the PettingZoo adapter, rendering."""

from __future__ import annotations

from envs.campus_delivery.authority import ApproveAll
from envs.campus_delivery.env import (
    ENV_NAME,
    N_ENV_ACTIONS,
    CampusDeliveryEnv,
    EnvConfig,
    decode_action,
    encode_action,
)
from envs.campus_delivery.render import Renderer, save_episode
from envs.campus_delivery.world import Layout, World, WorldSnapshot, build_layout

__all__ = [
    "ENV_NAME",
    "N_ENV_ACTIONS",
    "ApproveAll",
    "CampusDeliveryEnv",
    "EnvConfig",
    "Layout",
    "Renderer",
    "World",
    "WorldSnapshot",
    "build_layout",
    "decode_action",
    "encode_action",
    "save_episode",
]
