"""The observation tables of a campus: per situation, the observation vector, the action mask, the pose.

``observation = [row, col, heading + 1 (0 = none), goal_row, goal_col, f_1, ..., f_k]``: the ``f_j``
are the complete feature columns (door, crosswalk, then global features), each the value index + 1 of
what a robot senses in the situation, 0 where the feature does not apply. The tables hold everything
but the goal and the globals, which the env adds per robot and per episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.campus_delivery.layout import CROSSWALK, DOOR, DOOR_STATES, Layout, complete_feature_columns
from multicas.types import N_LEVELS, Pose

#: Offset of the feature columns in the observation vector (row, col, heading+1, goal_row, goal_col).
FEATURE_OFFSET = 5


@dataclass(frozen=True, eq=False)
class ObservationTables:
    """Per situation of a layout: its observation vector without goal and globals, its mask and pose.

    Attributes:
        columns: the feature columns, (kind, feature) in observation order.
        nvec: the number of values of each observation entry (the ``MultiDiscrete`` sizes).
        base: per situation, the observation vector with zeros for goal and globals,
            shape ``(n_situations, len(nvec))``.
        masks: per situation, the action mask over the 28 env actions; read-only, shared between
            situations with the same meaningful actions.
        poses: per situation, the pose (row, col, heading or -1, dynamic value or "").
        global_columns: the observation indices of the global features.
        global_codes: per global feature, value -> its code in the observation.
    """

    columns: tuple[tuple[str, str], ...]
    nvec: np.ndarray
    base: np.ndarray
    masks: list[np.ndarray]
    poses: list[Pose]
    global_columns: list[int]
    global_codes: list[dict[str, int]]


def build_observation_tables(layout: Layout) -> ObservationTables:
    """The observation tables of every situation of ``layout``."""
    campus = layout.campus
    columns = complete_feature_columns(campus)
    value_codes = [{v: j + 1 for j, v in enumerate(campus.features[k][f])} for k, f in columns]
    nvec = np.array(
        [campus.height, campus.width, 5, campus.height, campus.width]
        + [len(campus.features[k][f]) + 1 for k, f in columns],
        dtype=np.int64,
    )
    global_columns = [FEATURE_OFFSET + j for j, (k, _) in enumerate(columns) if k == "global"]
    n_sit = layout.n_situations
    base = np.zeros((n_sit, len(nvec)), dtype=np.int64)
    masks: list[np.ndarray] = []
    poses: list[Pose] = []
    mask_cache: dict[tuple[bool, ...], np.ndarray] = {}
    for s in range(n_sit):
        cell, heading, value = layout.situations[s]
        row, col = layout.row_col(cell)
        base[s, 0], base[s, 1], base[s, 2] = row, col, heading + 1
        kind = layout.kind[cell]
        if kind in (DOOR, CROSSWALK):
            name = "door" if kind == DOOR else "crosswalk"
            fixed = campus.obstacles[(row, col)].features
            for j, (k, f) in enumerate(columns):
                if k != name:
                    continue
                dynamic = DOOR_STATES[value] if kind == DOOR else layout.traffic_values[value]
                v = fixed.get(f, dynamic)  # the dynamic feature is the one without a fixed value
                base[s, FEATURE_OFFSET + j] = value_codes[j][v]
        ok = layout.meaningful_actions(s)
        mask = mask_cache.get(ok)
        if mask is None:
            mask = np.repeat(np.array(ok, dtype=np.int8), N_LEVELS)
            mask.setflags(write=False)
            mask_cache[ok] = mask
        masks.append(mask)
        poses.append(layout.situation_pose(s))
    return ObservationTables(
        columns=columns,
        nvec=nvec,
        base=base,
        masks=masks,
        poses=poses,
        global_columns=global_columns,
        global_codes=[value_codes[j - FEATURE_OFFSET] for j in global_columns],
    )


__all__ = ["FEATURE_OFFSET", "ObservationTables", "build_observation_tables"]
