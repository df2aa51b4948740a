"""``av_clpf/SumoIntersection-v0``: the AV MDP of Section VI-A-2 replayed in highway-env on SUMO geometry.

The tabular MDP (:mod:`av_clpf.road.mdp`) abstracts a drive through a SUMO network; this env
puts the same decisions into a continuous world: the network lifted to highway-env with IDM
background traffic (:mod:`av_clpf.worlds.highway_world`), driven by the decision loop every
continuous world shares (:mod:`av_clpf.worlds.driving`).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from av_clpf.core.domain import Environment
from av_clpf.road.actions import NUM_ACTIONS
from av_clpf.worlds.driving import DecisionLoop, Period
from av_clpf.worlds.grounding import Grounding
from av_clpf.worlds.highway_world import EGO_COLOR, EgoVehicle, HighwayWorld, HighwayWorldConfig

SumoIntersectionConfig = HighwayWorldConfig
"""The env's settings (the highway-env world's)."""


class SumoIntersectionEnv(gym.Env):
    """AV navigation on a SUMO network in highway-env (paper Section VI-A-2).

    ## Description
    The ego drives from a start to a goal junction of a SUMO network (any network the AV domain
    accepts: a bundled scenario name, a scenario ``.toml`` or a ``.net.xml[.gz]``), among IDM
    traffic that yields by SUMO's link states, on its own lanes too. Each step is one decision
    period (1 s, highway-env's policy period) of ``simulation_frequency`` substeps. The
    observation is the discrete MDP state ``(goal, approach, o, pr, s, x)`` read off the world:
    x is the distance of the ego's front to the stop line in position bins, s the nearest speed
    level (highway-env's target speeds), o whether a vehicle is inside the junction ahead on a
    link that crosses one of the ego's movements (SUMO ``foes`` bits), or about to enter it
    (only inside the near zone), pr whether the ego's movement is protected now (SUMO link state
    ``M``/``O``; at a traffic light, a green signal of the signal plan).

    ## Actions
    ``Discrete(16)``, a = d * 4 + m as in the MDP: d (left, straight, right, U-turn) is the
    movement taken when the ego crosses from the stop-line bin (a direction the junction lacks
    is replaced by the canonical one), m (accelerate, nothing, soft brake, hard brake) sets the
    target speed one level up, same, one down, two down; the ego ramps to it within the period,
    keeping a gap to a leader and holding at the line of a junction that is obstructed or red.
    ``info["action_mask"]`` is the MDP's mask.

    ## Rewards
    ``-decision_period`` per step (travel time, the MDP's nominal reward).

    ## Termination
    Terminated when the ego reaches the goal's stop line (the MDP's goal states) or collides;
    truncated after the MDP's ``max_steps``. ``info`` holds ``state``, ``c1``/``c2`` (the
    continuous constraint violations of the step, :meth:`Grounding.violations`), ``collision``,
    ``at_fault``, ``action_mask``, ``approach``, ``distance`` [m], ``speed`` [m/s],
    ``obstructed``, ``max_decel``, ``paper_state``.

    Args:
        network: Bundled AV scenario name, scenario TOML, SUMO network file, or an already
            loaded AV :class:`~av_clpf.core.domain.Environment`.
        render_mode: None or ``"rgb_array"`` (H x W x 3 uint8 frames centred on the ego).
        config: Overrides of :class:`~av_clpf.worlds.highway_world.HighwayWorldConfig` (flat field
            names or sub-dicts).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self,
        network: str | os.PathLike[str] | Environment = "train",
        render_mode: str | None = None,
        config: dict[str, Any] | HighwayWorldConfig | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.cfg = (
            config if isinstance(config, HighwayWorldConfig) else HighwayWorldConfig.from_overrides(config)
        )
        if isinstance(network, Environment):
            self.environment = network
        else:
            from av_clpf.road import load_environment

            self.environment = load_environment(network)
        self.grounding = Grounding(self.environment, self.cfg.grounding)
        self.world = HighwayWorld(self.environment, self.grounding, self.cfg)
        self.loop = DecisionLoop(self.world, self.grounding, self.cfg.loop)
        self.network = self.world.network
        self.graph = self.grounding.graph
        self.layout = self.grounding.layout
        self.mdp = self.environment.mdp
        self.max_steps = int(self.environment.max_steps)
        self.period = self.world.period
        self.substeps = self.world.substeps
        self.observation_space = spaces.Discrete(self.layout.num_states)
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self._renderer = None
        self.steps = 0
        self.state = 0

    @property
    def road(self):
        return self.world.road

    @property
    def ego(self) -> EgoVehicle | None:
        return self.world.ego

    # -- gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        self.loop.begin(self.np_random)
        self.steps = 0
        self.state = self.loop.state
        return self.state, self._info(None)

    def step(self, action: int) -> tuple[int, float, bool, bool, dict]:
        period = self.loop.act(int(action))
        self.steps += 1
        self.state = self.loop.state
        terminated = bool(self.loop.at_goal or period.collision)
        truncated = bool(not terminated and self.steps >= self.max_steps)
        return self.state, -self.period, terminated, truncated, self._info(period)

    def _info(self, period: Period | None) -> dict:
        state = self.state
        live = self.grounding.nearest_live_state(state)
        paper = self.environment.meta.paper_state(np.array([state]))
        return {
            "state": int(state),
            "c1": bool(period and period.c1),
            "c2": bool(period and period.c2),
            "collision": bool(period and period.collision),
            "at_fault": bool(period and period.at_fault),
            "action_mask": self.mdp.action_mask[live].copy(),
            "approach": int(self.loop.approach),
            "distance": float(self.loop.distance),
            "speed": float(self.ego.speed),
            "obstructed": bool(self.loop.obstructed_now),
            "max_decel": float(period.max_decel) if period else 0.0,
            "paper_state": {k: int(v[0]) for k, v in paper.items()},
        }

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from av_clpf.worlds.graphics import SceneRenderer

        if self._renderer is None:
            self._renderer = SceneRenderer(self.network, self.cfg.highway)
        return self._renderer.render(self.road, self.ego)

    def close(self) -> None:
        self._renderer = None


__all__ = ["EGO_COLOR", "EgoVehicle", "SumoIntersectionConfig", "SumoIntersectionEnv"]
