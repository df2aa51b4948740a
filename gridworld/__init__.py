"""The box-pushing domain of MB-CLPF (Section VI-A-1): ASCII maps -> :class:`Environment`.

Imports only from :mod:`av_clpf.core` (and the shared error and scenario helpers).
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
