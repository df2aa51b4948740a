"""The autonomous-vehicle navigation domain of MB-CLPF (paper Section VI-A-2) on SUMO networks.

Pipeline: :mod:`~av_clpf.road.network` (SUMO ``.net.xml`` -> intersection/approach graph),
:mod:`~av_clpf.road.discretize` (highway-env-grounded constants, :class:`AVConfig`),
:mod:`~av_clpf.road.mdp` (graph -> :class:`~av_clpf.core.mdp.TabularMDP`),
:mod:`~av_clpf.road.domain` (-> :class:`~av_clpf.core.domain.Environment`).

The tabular domain only; the continuous worlds that drive its policies are :mod:`av_clpf.worlds`.
May import only :mod:`av_clpf.core` and the leaf modules (errors, scenarios); never gridworld,
the worlds, the experiments or the CLI.
"""

from __future__ import annotations

from av_clpf.road.discretize import DIRECTIONS, MODULATIONS, AVConfig
from av_clpf.road.domain import FEATURE_SETS, environment_from_graph, load_environment
from av_clpf.road.mdp import ACTION_NAMES, RoadMDP, StateLayout, build_road_mdp
from av_clpf.road.network import HEADINGS, RoadGraph, read_network

__all__ = [
    "ACTION_NAMES",
    "DIRECTIONS",
    "FEATURE_SETS",
    "HEADINGS",
    "MODULATIONS",
    "AVConfig",
    "RoadGraph",
    "RoadMDP",
    "StateLayout",
    "build_road_mdp",
    "environment_from_graph",
    "load_environment",
    "read_network",
]
