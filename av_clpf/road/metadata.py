"""What an AV :class:`~av_clpf.core.domain.Environment` carries beyond the core contract."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from av_clpf.road.discretize import AVConfig
from av_clpf.road.mdp import RoadMDP, StateLayout
from av_clpf.road.network import RoadGraph


@dataclass(frozen=True, eq=False)
class AVMeta:
    """The network, the tabular model and the scenario behind one AV environment (``env.meta``).

    The continuous worlds (:mod:`av_clpf.worlds`) and the renderers read it; the core ignores it.
    """

    graph: RoadGraph
    """The intersection/approach graph read off the SUMO network."""
    road: RoadMDP
    """The tabular model built on it (states, masks, constraints, hand-back targets)."""
    config: AVConfig
    """The domain constants it was built with (the scenario's ``[config]`` applied)."""
    layout: StateLayout
    """How a state index encodes ``(goal, approach, o, pr, s, x)``."""
    goals: tuple[str, ...]
    """SUMO junction ids of the goal set."""
    paper_state: Callable[[np.ndarray], dict[str, np.ndarray]]
    """states [n] -> the paper's tuple (id, o, pr, s, x, theta) plus goal and approach."""
    feature_names: tuple[str, ...] = ()
    """Names of the columns of phi(s, a) (``AVConfig.features``)."""
    network_file: Path | None = None
    """The ``.net.xml``/``.net.xml.gz`` file, an absolute path (None for a graph built in memory)."""
    role: str | None = None
    """``train`` or ``test``, from a scenario TOML (None for a bare network file)."""
    description: str = ""
    """The scenario TOML's description."""
    scenario_file: Path | None = None
    """The scenario TOML (None for a bare network file)."""
    calibration_file: Path | None = None
    """The calibration the MDP's dynamics come from (None: uncalibrated, ``road.dynamics.source``)."""
