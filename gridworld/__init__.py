"""The box-pushing domain of MB-CLPF (Section VI-A-1): ASCII maps -> :class:`Environment`.

:mod:`~gridworld.maps` (the map format), :mod:`~gridworld.box_pushing` (map -> the core's
Environment, with :class:`~gridworld.box_pushing.GridMeta`), :mod:`~gridworld.rendering` (H x W x 3
frames), :mod:`~gridworld.replay` (a deployed policy as frames) and :mod:`~gridworld.graphics`
(Fig. 2 heatmaps).

May import only :mod:`av_clpf.core` and the leaf modules (errors, scenarios); never the AV domain,
the worlds, the experiments or the CLI.
"""

from __future__ import annotations

from gridworld.box_pushing import (
    ACTION_NAMES,
    FEATURE_DIM,
    BoxPushingConfig,
    load_environment,
    make_environment,
)
from gridworld.maps import GridMap, parse_map

__all__ = [
    "ACTION_NAMES",
    "FEATURE_DIM",
    "BoxPushingConfig",
    "GridMap",
    "load_environment",
    "make_environment",
    "parse_map",
]
