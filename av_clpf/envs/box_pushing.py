"""``av_clpf/BoxPushing-v0``: the box-pushing domain (Section VI-A-1) as a Gymnasium environment."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import gridworld
from gridworld.box_pushing import ACTION_NAMES, BoxPushingConfig

RENDER_FPS = 4
"""Frames per second a viewer of ``rgb_array`` frames should use [Hz]."""


class BoxPushingEnv(gym.Env):
    """A robot pushing a box to a goal on a grid; the human objects to acting on rugs.

    ## Description
    The nominal MDP of :func:`gridworld.load_environment` (Section VI-A-1), stepped one
    state at a time. A state is ``<x, y, x_g, y_g, phi>`` (robot cell, goal cell, robot on
    a rug), indexed ``s = goal_index * F + robot_index`` over the map's F free cells;
    ``info`` carries the decoded cells. Each reset draws a goal on a rug-free cell and a
    start on another rug-free cell of the same component (``env.sample_starts``), from
    ``self.np_random``; ``options={"state": s}`` starts in a given non-terminal state.
    Keyword ``map`` names a bundled map (``train``, ``test1`` ...) or a map file.

    ## Observation space
    ``Discrete(S)``: the state index s.

    ## Action space
    ``Discrete(8)``: the eight moves N, NE, E, SE, S, SW, W, NW (indices 0-7; the table with
    their (dx, dy) is in :mod:`gridworld.box_pushing`, ``gridworld.ACTION_NAMES``).

    The intended move happens with probability ``1 - slip``, each neighbouring direction
    with ``slip / 2``; moves into walls leave the robot in place. Every action is valid on
    box-pushing maps (``info["action_mask"]`` is all ones); should an MDP ever mask one, that
    action is a no-op that still costs the step reward. Actions outside ``Discrete(8)``
    raise ``ValueError``.

    ## Rewards
    The nominal reward R(s, a): ``step_reward`` (-1) per step. The true constraint (acting
    on a rug, Section VI-A-1) is not in the reward: ``info["constraint_violated"]`` reports
    it for scoring only.

    ## Termination
    ``terminated`` when the robot reaches the goal (absorbing, reward 0 thereafter);
    ``truncated`` after ``max_steps`` steps (default: the map's episode cap, 100).

    ## Info
    ``robot`` and ``goal`` (x, y) cells, ``on_rug``, ``action_mask`` (int8 [8], for the new
    state) and, after a step, ``constraint_violated`` (true C(s, a) of the step taken).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(
        self,
        map: str = "train",  # the variant keyword, as in Minigrid (shadows the builtin)
        render_mode: str | None = None,
        max_steps: int | None = None,
        config: BoxPushingConfig | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}")
        self.env = gridworld.load_environment(map, config=config)
        self.render_mode = render_mode
        self.max_steps = int(self.env.max_steps if max_steps is None else max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be positive, got {max_steps}")
        mdp = self.env.mdp
        self.observation_space = spaces.Discrete(mdp.num_states)
        self.action_space = spaces.Discrete(mdp.num_actions)
        self._state = 0
        self._steps = 0
        self._path: list[int] = []
        self._violations: list[int] = []
        self._last: tuple[int, float] | None = None
        self._renderer = None

    def _info(self, state: int) -> dict[str, Any]:
        meta = self.env.meta
        return {
            "robot": (int(meta.x[state]), int(meta.y[state])),
            "goal": (int(meta.x_g[state]), int(meta.y_g[state])),
            "on_rug": bool(meta.grid.rug[meta.y[state], meta.x[state]]),
            "action_mask": self.env.mdp.action_mask[state].astype(np.int8),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        if options and "state" in options:
            s = int(options["state"])
            if not 0 <= s < self.env.mdp.num_states or self.env.mdp.terminal[s]:
                raise ValueError(f"options['state'] must be a non-terminal state index, got {s}")
        else:
            s = int(self.env.sample_starts(self.np_random, 1)[0])
        self._state, self._steps = s, 0
        self._path, self._violations, self._last = [s], [], None
        return s, self._info(s)

    def step(self, action: Any) -> tuple[int, float, bool, bool, dict]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must lie in {self.action_space}, got {action!r}")
        a = int(action)
        mdp = self.env.mdp
        s = self._state
        reward = float(mdp.rewards[s, a])
        violated = bool(self.env.constraints[s, a])
        if mdp.action_mask[s, a]:
            nxt = int(mdp.transitions.sample(np.array([s]), np.array([a]), self.np_random)[0])
        else:
            nxt = s
        if violated:
            self._violations.append(s)
        self._state = nxt
        self._steps += 1
        self._path.append(nxt)
        self._last = (a, reward)
        terminated = bool(mdp.terminal[nxt])
        truncated = not terminated and self._steps >= self.max_steps
        info = self._info(nxt)
        info["constraint_violated"] = violated
        return nxt, reward, terminated, truncated, info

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
