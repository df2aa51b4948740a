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
from av_clpf.envs.masking import ValidActions
from av_clpf.envs.observations import Observation, StateTuple
from av_clpf.envs.observations import check as check_observation
from av_clpf.road.actions import NUM_ACTIONS, Direction, Modulation, action_index
from av_clpf.road.network import HEADINGS
from av_clpf.worlds.driving import DecisionLoop, Period
from av_clpf.worlds.grounding import Grounding
from av_clpf.worlds.highway_world import EGO_COLOR, EgoVehicle, HighwayWorld, HighwayWorldConfig

SumoIntersectionConfig = HighwayWorldConfig
"""The env's settings (the highway-env world's)."""


DEFAULT_PREFERENCE = tuple(
    int(action_index(d, m))
    for d in (Direction.STRAIGHT, Direction.RIGHT, Direction.LEFT, Direction.UTURN)
    for m in (Modulation.NOTHING, Modulation.SOFT_BRAKE, Modulation.ACCELERATE, Modulation.HARD_BRAKE)
)
"""The AV's preference order of actions (:attr:`ValidActions.action_preference`): keep the speed,
else brake softly, else accelerate, else brake hard, going straight if the junction allows it
(away from the stop line only the canonical direction is valid, so it is the one taken)."""


class SumoIntersectionEnv(ValidActions, gym.Env):
    """AV navigation on a SUMO network in highway-env (paper Section VI-A-2).

    ## Description
    The ego drives from a start to a goal junction of a SUMO network (any network the AV domain
    accepts: a bundled scenario name, a scenario ``.toml`` or a ``.net.xml[.gz]``), among IDM
    traffic that yields by SUMO's link states, on its own lanes too. Each step is one decision
    period (1 s, highway-env's policy period) of ``simulation_frequency`` substeps. The state
    is the discrete MDP state ``(goal, approach, o, pr, s, x)`` read off the world: x is the
    distance of the ego's front to the stop line in position bins, s the nearest speed level
    (highway-env's target speeds), o whether a vehicle is inside the junction ahead on a link that
    crosses one of the ego's movements (SUMO ``foes`` bits), or about to enter it (only inside the
    near zone), pr whether the ego's movement is protected now (SUMO link state ``M``/``O``; at a
    traffic light, a green signal of the signal plan).

    ## Action space
    ``Discrete(16)``, a = d * 4 + m as in the MDP (:mod:`av_clpf.road.actions`):

    | Num | Direction d (at the junction ahead) | Num | Modulation m (this period) |
    |-----|-------------------------------------|-----|----------------------------|
    | 0-3 | left | 0, 4, 8, 12 | accelerate: target speed one level up |
    | 4-7 | straight | 1, 5, 9, 13 | nothing: same level |
    | 8-11 | right | 2, 6, 10, 14 | soft brake: one level down |
    | 12-15 | U-turn | 3, 7, 11, 15 | hard brake: two levels down |

    The direction is the movement taken when the ego crosses from the stop-line bin. The ego ramps
    to the target speed within the period, keeping a gap to a leader and holding at the line of
    a junction that is obstructed or red. Which actions are valid is the MDP's mask
    (``action_masks()``, ``info["action_mask"]``; often one or two of 16). An invalid action is
    replaced by the state's default action, the first valid one of :data:`DEFAULT_PREFERENCE`
    (keep the speed, else brake softly, else accelerate, else brake hard; straight first);
    ``info["invalid_action"]`` says so and the env warns once (the rule of every env of this kit,
    :mod:`av_clpf.envs.masking`). Actions outside ``Discrete(16)`` raise ``ValueError``.

    ## Observation space
    Keyword ``observation`` (:mod:`av_clpf.envs.observations`):

    | option | space | value |
    |--------|-------|-------|
    | ``"index"`` (default) | ``Discrete(S)`` | the MDP state index |
    | ``"tuple"`` | ``MultiDiscrete([J, 2, 2, NS, NX, 4, J])`` | ``(id, o, pr, s, x, theta, goal)`` |
    | ``"dict"`` | ``Dict`` of ``Discrete`` | the same, by those names |

    The paper's tuple (id, o, pr, s, x, theta) plus the goal: id the junction ahead and goal the
    goal junction (indices into ``RoadGraph.junction_ids``, J of them), o obstructed, pr
    protected, s the speed level (NS levels), x the position bin (NX bins, NX - 1 at the stop
    line), theta the heading at the stop line (N, E, S, W).

    ## Rewards
    ``-decision_period`` per step (travel time, the MDP's nominal reward).

    ## Termination
    Terminated when the ego reaches the goal's stop line (the MDP's goal states) or collides;
    truncated after the MDP's ``max_steps`` (T). ``gymnasium.make`` adds a ``TimeLimit`` of
    ``max_episode_steps`` (registered: the ``train`` network's T, :data:`av_clpf.envs.MAX_EPISODE_STEPS`).

    ## Info
    ``state``, ``c1``/``c2`` (the continuous constraint violations of the step,
    :meth:`Grounding.violations`), ``collision``, ``at_fault``, ``action_mask``, ``invalid_action``,
    ``action_taken``, ``approach``, ``distance`` [m], ``speed`` [m/s], ``obstructed``, ``max_decel``,
    ``paper_state``.

    ## Registered configurations
    ``av_clpf/SumoIntersection-v0``; variants by keyword: ``network``, ``observation``, ``config``.

    Args:
        network: Bundled AV scenario name, scenario TOML, SUMO network file, or an already
            loaded AV :class:`~av_clpf.core.domain.Environment`.
        render_mode: None or ``"rgb_array"`` (H x W x 3 uint8 frames centred on the ego).
        config: Overrides of :class:`~av_clpf.worlds.highway_world.HighwayWorldConfig` (flat field
            names or sub-dicts).
        observation: ``"index"``, ``"tuple"`` or ``"dict"`` (the table above).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}
    action_preference = DEFAULT_PREFERENCE

    def __init__(
        self,
        network: str | os.PathLike[str] | Environment = "train",
        render_mode: str | None = None,
        config: dict[str, Any] | HighwayWorldConfig | None = None,
        observation: Observation = "index",
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.observation = check_observation(observation)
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
        junctions = len(self.graph.junction_ids)
        self.state_tuple = StateTuple(
            ("id", "o", "pr", "s", "x", "theta", "goal"),
            (junctions, 2, 2, self.layout.num_speeds, self.layout.num_positions, len(HEADINGS), junctions),
        )
        self.observation_space = self.state_tuple.space(observation, self.layout.num_states)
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
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.loop.begin(self.np_random)
        self.steps = 0
        self.state = self.loop.state
        return self._obs(), self._info(None)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        live = self.grounding.nearest_live_state(self.state)
        a, invalid = self.valid_action(action)
        period = self.loop.act(a, live)
        self.steps += 1
        self.state = self.loop.state
        terminated = bool(self.loop.at_goal or period.collision)
        truncated = bool(not terminated and self.steps >= self.max_steps)
        return self._obs(), -self.period, terminated, truncated, self._info(period, a, invalid)

    def current_mask(self) -> np.ndarray:
        """The MDP's mask of the state the MDP acts in (:meth:`Grounding.nearest_live_state`)."""
        return self.mdp.action_mask[self.grounding.nearest_live_state(self.state)]

    def _paper_state(self) -> dict[str, int]:
        return {k: int(v[0]) for k, v in self.environment.meta.paper_state(np.array([self.state])).items()}

    def _obs(self) -> int | np.ndarray | dict[str, int]:
        paper = self._paper_state()
        values = np.array([paper[n] for n in self.state_tuple.names], np.int64)
        return self.state_tuple.observe(self.observation, self.state, values)

    def _info(self, period: Period | None, action: int = -1, invalid: bool = False) -> dict:
        return {
            "state": int(self.state),
            "c1": bool(period and period.c1),
            "c2": bool(period and period.c2),
            "collision": bool(period and period.collision),
            "at_fault": bool(period and period.at_fault),
            "action_mask": self.current_mask().copy(),
            "invalid_action": invalid,
            "action_taken": action,
            "approach": int(self.loop.approach),
            "distance": float(self.loop.distance),
            "speed": float(self.ego.speed),
            "obstructed": bool(self.loop.obstructed_now),
            "max_decel": float(period.max_decel) if period else 0.0,
            "paper_state": self._paper_state(),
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


__all__ = ["DEFAULT_PREFERENCE", "EGO_COLOR", "EgoVehicle", "SumoIntersectionConfig", "SumoIntersectionEnv"]
