"""Implementation of the campus delivery env: the world, the PettingZoo adapter, rendering."""

from __future__ import annotations

from envs.campus_delivery.actions import N_ENV_ACTIONS, decode_action, encode_action
from envs.campus_delivery.authority import ApproveAll
from envs.campus_delivery.config import ENV_NAME, EnvConfig
from envs.campus_delivery.env import CampusDeliveryEnv
from envs.campus_delivery.layout import Layout, build_layout
from envs.campus_delivery.render import Renderer, save_episode
from envs.campus_delivery.world import World, WorldSnapshot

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
