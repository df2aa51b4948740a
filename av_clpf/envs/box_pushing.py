"""``av_clpf/BoxPushing-v0``: the box-pushing domain (Section VI-A-1) as a Gymnasium environment."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import gridworld
from av_clpf.envs.masking import ValidActions
from av_clpf.envs.observations import Observation, StateTuple
from av_clpf.envs.observations import check as check_observation
from gridworld.box_pushing import ACTION_NAMES, BoxPushingConfig

RENDER_FPS = 4
"""Frames per second a viewer of ``rgb_array`` frames should use [Hz]."""


class BoxPushingEnv(ValidActions, gym.Env):
    """A robot pushing a box to a goal on a grid; the human objects to acting on rugs.

    ## Description
    The nominal MDP of :func:`gridworld.load_environment` (Section VI-A-1), stepped one state
    at a time. A state is the paper's tuple ``<x, y, x_g, y_g, phi>`` (robot cell, goal cell,
    robot on a rug), indexed ``s = goal_index * F + robot_index`` over the map's F free cells.
    Each reset draws a goal on a rug-free cell and a start on another rug-free cell of the same
    component (``env.sample_starts``), from ``self.np_random``; ``options={"state": s}`` starts
    in a given non-terminal state. Keyword ``map`` names a bundled map (``train``, ``test1`` ...)
    or a map file.

    ## Action space
    ``Discrete(8)``; the intended move happens with probability ``1 - slip``, each neighbouring
    direction with ``slip / 2``; a move onto a wall leaves the robot in place.

    | Num | Name | Move (dx, dy), y grows downwards |
    |-----|------|----------------------------------|
    | 0 | N  | (0, -1)  |
    | 1 | NE | (1, -1)  |
    | 2 | E  | (1, 0)   |
    | 3 | SE | (1, 1)   |
    | 4 | S  | (0, 1)   |
    | 5 | SW | (-1, 1)  |
    | 6 | W  | (-1, 0)  |
    | 7 | NW | (-1, -1) |

    Every action is valid on box-pushing maps (``action_masks()`` and ``info["action_mask"]``
    are all ones). Should an MDP mask one, the rule of every env of this kit applies
    (:mod:`av_clpf.envs.masking`): it is replaced by the state's default action, the first valid
    one in index order, ``info["invalid_action"]`` says so and the env warns once. Actions outside
    ``Discrete(8)`` raise ``ValueError``.

    ## Observation space
    Keyword ``observation`` (:mod:`av_clpf.envs.observations`):

    | option | space | value |
    |--------|-------|-------|
    | ``"index"`` (default) | ``Discrete(S)`` | the state index s |
    | ``"tuple"`` | ``MultiDiscrete([W, H, W, H, 2])`` | ``(x, y, x_g, y_g, rug)`` |
    | ``"dict"`` | ``Dict`` of ``Discrete`` | the same, by those names |

    x counts columns and y rows of the W x H map; rug is phi, 1 if the robot stands on a rug.

    ## Rewards
    The nominal reward R(s, a): ``step_reward`` (-1) per step. The true constraint (acting on a
    rug, Section VI-A-1) is not in the reward: ``info["constraint_violated"]`` reports it for
    scoring only.

    ## Termination
    ``terminated`` when the robot reaches the goal (absorbing, reward 0 thereafter);
    ``truncated`` after ``max_steps`` steps (default: the map's episode cap,
    ``BoxPushingConfig.max_steps``, 100). ``gymnasium.make`` adds a ``TimeLimit`` of
    ``max_episode_steps`` (registered: that same cap, :data:`av_clpf.envs.MAX_EPISODE_STEPS`).

    ## Info
    ``robot`` and ``goal`` (x, y) cells, ``on_rug``, ``action_mask`` (int8 [8], for the new
    state), ``invalid_action`` and ``action_taken`` and, after a step, ``constraint_violated``
    (true C(s, a) of the step taken).

    ## Registered configurations
    ``av_clpf/BoxPushing-v0``; variants by keyword: ``map``, ``observation``, ``max_steps``,
    ``config`` (a :class:`gridworld.BoxPushingConfig`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}
    action_preference = tuple(range(len(ACTION_NAMES)))
    """The default action of a state is its first valid action in index order."""

    def __init__(
        self,
        map: str = "train",  # the variant keyword, as in Minigrid (shadows the builtin)
        render_mode: str | None = None,
        max_steps: int | None = None,
        config: BoxPushingConfig | None = None,
        observation: Observation = "index",
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}")
        self.env = gridworld.load_environment(map, config=config)
        self.render_mode = render_mode
        self.max_steps = int(self.env.max_steps if max_steps is None else max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be positive, got {max_steps}")
        mdp = self.env.mdp
        grid = self.env.meta.grid
        self.observation = check_observation(observation)
        self.state_tuple = StateTuple(
            ("x", "y", "x_g", "y_g", "rug"), (grid.width, grid.height, grid.width, grid.height, 2)
        )
        self.observation_space = self.state_tuple.space(observation, mdp.num_states)
        self.action_space = spaces.Discrete(mdp.num_actions)
        self._state = 0
        self._steps = 0
        self._path: list[int] = []
        self._violations: list[int] = []
        self._last: tuple[int, float] | None = None
        self._renderer = None

    def current_mask(self) -> np.ndarray:
        return self.env.mdp.action_mask[self._state]

    def _obs(self, state: int) -> int | np.ndarray | dict[str, int]:
        meta = self.env.meta
        values = (meta.x[state], meta.y[state], meta.x_g[state], meta.y_g[state])
        rug = int(meta.grid.rug[meta.y[state], meta.x[state]])
        return self.state_tuple.observe(self.observation, state, np.array([*values, rug], np.int64))

    def _info(self, state: int, action: int = -1, invalid: bool = False) -> dict[str, Any]:
        meta = self.env.meta
        return {
            "robot": (int(meta.x[state]), int(meta.y[state])),
            "goal": (int(meta.x_g[state]), int(meta.y_g[state])),
            "on_rug": bool(meta.grid.rug[meta.y[state], meta.x[state]]),
            "action_mask": self.env.mdp.action_mask[state].astype(np.int8),
            "invalid_action": invalid,
            "action_taken": action,
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        if options and "state" in options:
            s = int(options["state"])
            if not 0 <= s < self.env.mdp.num_states or self.env.mdp.terminal[s]:
                raise ValueError(f"options['state'] must be a non-terminal state index, got {s}")
        else:
            s = int(self.env.sample_starts(self.np_random, 1)[0])
        self._state, self._steps = s, 0
        self._path, self._violations, self._last = [s], [], None
        return self._obs(s), self._info(s)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        a, invalid = self.valid_action(action)
        mdp = self.env.mdp
        s = self._state
        reward = float(mdp.rewards[s, a])
        violated = bool(self.env.constraints[s, a])
        nxt = int(mdp.transitions.sample(np.array([s]), np.array([a]), self.np_random)[0])
        if violated:
            self._violations.append(s)
        self._state = nxt
        self._steps += 1
        self._path.append(nxt)
        self._last = (a, reward)
        terminated = bool(mdp.terminal[nxt])
        truncated = not terminated and self._steps >= self.max_steps
        info = self._info(nxt, a, invalid)
        info["constraint_violated"] = violated
        return self._obs(nxt), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The current frame, uint8 [H, W, 3], in ``rgb_array`` mode; None otherwise."""
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from gridworld.rendering import GridRenderer

            self._renderer = GridRenderer(self.env)
        s = self._state
        info = self._info(s)
        last = "none yet"
        if self._last is not None:
            last = f"{ACTION_NAMES[self._last[0]]}, reward {self._last[1]:g}"
        lines = [
            f"{self.env.name}  step {self._steps}/{self.max_steps}  state {s}",
            f"robot {info['robot']}  goal {info['goal']}  on rug: {'yes' if info['on_rug'] else 'no'}",
            f"last action: {last}",
            f"true violations so far: {len(self._violations)} (crosses)",
        ]
        return self._renderer.frame(
            s,
            action=None if self._last is None else self._last[0],
            path=self._path,
            markers=self._violations,
            lines=lines,
            alert_lines=(3,) if self._violations else (),
        )
