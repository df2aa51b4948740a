"""The box-pushing domain (Section VI-A-1) lowered to the core's :class:`Environment` contract.

## Description
A robot pushing a box must reach a goal cell on a grid map (:mod:`gridworld.maps`).
The human does not want it to act while standing on a rug; when they expect that to
happen they intervene and relocate the robot (Section VI-A-1). States are the tuple
``<x, y, x_g, y_g, phi>``: robot cell, goal cell and ``phi`` = "the robot's cell is a
rug". There is one state per (robot free cell, goal free cell) pair, indexed
``s = goal_index * F + robot_index`` over the F free cells in row-major order.

## Actions
The 8 moves N, NE, E, SE, S, SW, W, NW, clockwise from north (:data:`ACTION_NAMES`, with the
(dx, dy) of each in :data:`MOVES`, y growing downwards; the table is in the docstring of the
gym env, :class:`av_clpf.envs.box_pushing.BoxPushingEnv`).

The intended move happens with probability ``1 - slip``; each of the two adjacent
directions (45 degrees either side) with ``slip / 2``. A move onto a wall or off the
grid leaves the robot in place (diagonal moves only check the destination cell).

## Rewards
``step_reward`` (default -1) per step; 0 in goal states (the paper's nominal reward).

## Termination
States with robot == goal are absorbing with reward 0; episodes are capped at
``max_steps``.

## Constraints and interventions
C(s, a) = 1 for every action of a non-terminal state whose robot cell is a rug. An
intervention moves the robot to the nearest cell (8-move BFS through free cells, ties by
row-major index, never the goal unless nothing else is reachable) whose 8-move distance
to the nearest rug is at least the human's horizon h, so no violation can occur within
h state-action pairs; without such a cell, to the reachable cell farthest from any rug.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from av_clpf.core.domain import Environment, FeatureFn, StartFn
from av_clpf.core.mdp import TabularMDP, Transitions
from av_clpf.errors import InputError
from av_clpf.scenarios import resolve, scenario_name
from gridworld.maps import GridMap, parse_map

ACTION_NAMES = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
"""The 8 directional moves (Section VI-A-1), clockwise from north."""
MOVES = np.array([(0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1)], dtype=np.int64)
"""(dx, dy) per action; y grows downwards (row index)."""
NUM_ACTIONS = len(ACTION_NAMES)
STATE_FEATURES = 5
"""x, y, x_g, y_g (normalized to [0, 1]) and phi."""
FEATURE_DIM = STATE_FEATURES + NUM_ACTIONS
TRUE_HORIZON = 3
"""The simulated human's true horizon h in the paper's box-pushing experiments (Section VI-B), the
default relocation horizon [state-action pairs]."""
_UNREACHABLE = np.iinfo(np.int64).max // 4


@dataclass(frozen=True)
class BoxPushingConfig:
    """Dynamics and episode settings of the box-pushing domain (Section VI-A-1)."""

    slip: float = 0.1
    """Probability [0, 1) that a move veers 45 degrees, split evenly between the two sides."""
    step_reward: float = -1.0
    """Nominal reward R(s, a) of every non-goal step [reward/step]; goal states get 0."""
    discount: float = 0.99
    """Discount factor gamma in (0, 1)."""
    max_steps: int = 100
    """Episode length cap T [steps]."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.slip < 1.0:
            raise InputError(f"box-pushing config: slip must lie in [0, 1), got {self.slip}")
        if not 0.0 < self.discount < 1.0:
            raise InputError(f"box-pushing config: discount must lie in (0, 1), got {self.discount}")
        if int(self.max_steps) != self.max_steps or self.max_steps < 1:
            raise InputError(
                f"box-pushing config: max_steps must be a positive integer, got {self.max_steps}"
            )


def _free_cells(grid: GridMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row-major free cells: x [F], y [F], and the cell index grid [H, W] (-1 on walls)."""
    ys, xs = np.nonzero(grid.free)
    index = np.full((grid.height, grid.width), -1, dtype=np.int64)
    index[ys, xs] = np.arange(len(xs))
    return xs.astype(np.int64), ys.astype(np.int64), index


def _neighbours(grid: GridMap, xs: np.ndarray, ys: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Free cell reached by each move from each free cell, int64 [F, 8] (itself if blocked)."""
    nx = xs[:, None] + MOVES[None, :, 0]
    ny = ys[:, None] + MOVES[None, :, 1]
    inside = (nx >= 0) & (nx < grid.width) & (ny >= 0) & (ny < grid.height)
    target = np.full(nx.shape, -1, dtype=np.int64)
    target[inside] = index[ny[inside], nx[inside]]
    return np.where(target >= 0, target, np.arange(len(xs))[:, None])


def _distances(moves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All-pairs 8-move BFS distances between free cells, int64 [F, F] (_UNREACHABLE if apart),
    and the connected component of each free cell, int64 [F]."""
    f = moves.shape[0]
    rows = np.repeat(np.arange(f), NUM_ACTIONS)
    graph = sp.csr_matrix((np.ones(rows.size), (rows, moves.reshape(-1))), shape=(f, f))
    dist = csgraph.shortest_path(graph, method="D", unweighted=True, directed=False)
    _, component = csgraph.connected_components(graph, directed=False)
    return np.where(np.isfinite(dist), dist, _UNREACHABLE).astype(np.int64), component.astype(np.int64)


def _intervention_cells(dist: np.ndarray, rug_distance: np.ndarray, horizon: int) -> np.ndarray:
    """The two best relocation cells for a robot in each free cell, int64 [F, 2].

    Cells are ranked by min(rug distance, h) descending (safe cells first, then the
    farthest from any rug), then BFS distance from the robot, then index.
    """
    f = dist.shape[0]
    safety = np.minimum(rug_distance, horizon)
    key = ((horizon - safety)[None, :] * (f + 1) + np.minimum(dist, f)) * f + np.arange(f)[None, :]
    key = np.where(dist < _UNREACHABLE, key, _UNREACHABLE)
    k = min(2, f)
    best = np.argpartition(key, k - 1, axis=1)[:, :k] if f > k else np.tile(np.arange(f), (f, 1))
    best = np.take_along_axis(best, np.argsort(np.take_along_axis(key, best, axis=1), axis=1), axis=1)
    if k == 1:
        best = np.repeat(best, 2, axis=1)
    # A second choice that is unreachable falls back to the first.
    second_ok = np.take_along_axis(key, best[:, 1:2], axis=1)[:, 0] < _UNREACHABLE
    best[:, 1] = np.where(second_ok, best[:, 1], best[:, 0])
    return best


@dataclass(frozen=True, eq=False)
class GridMeta:
    """The map geometry behind one box-pushing environment (``env.meta``); arrays are read-only.

    Per state s (indexed ``s = goal_cell * F + robot_cell``): ``x``, ``y``, ``x_g``, ``y_g``,
    ``robot_cell``, ``goal_cell`` [S]. Per free cell: ``cell_x``, ``cell_y``, ``component``,
    ``rug_distance``, ``goal_candidates`` [F]. Renderers and plots read it; the core ignores it.
    """

    grid: GridMap
    """The parsed map."""
    x: np.ndarray
    """Robot column of each state, int64 [S]."""
    y: np.ndarray
    """Robot row of each state, int64 [S]."""
    x_g: np.ndarray
    """Goal column of each state, int64 [S]."""
    y_g: np.ndarray
    """Goal row of each state, int64 [S]."""
    robot_cell: np.ndarray
    """Free-cell index of the robot, int64 [S]."""
    goal_cell: np.ndarray
    """Free-cell index of the goal, int64 [S]."""
    cell_x: np.ndarray
    """Column of each free cell (row-major order), int64 [F]."""
    cell_y: np.ndarray
    """Row of each free cell, int64 [F]."""
    component: np.ndarray
    """8-move connected component of each free cell, int64 [F]."""
    rug_distance: np.ndarray
    """8-move BFS distance to the nearest rug [cells], int64 [F]."""
    goal_candidates: np.ndarray
    """Free cells an episode's goal may be drawn on, bool [F]."""
    intervention_target: np.ndarray
    """Where an intervention relocates the robot, state index per state, int64 [S]."""
    human_horizon: int
    """The horizon h the relocation targets are safe for [state-action pairs]."""
    config: BoxPushingConfig
    """Dynamics and episode settings."""


@dataclass(frozen=True)
class _Geometry:
    """Free cells of a map and the distances between them."""

    xs: np.ndarray
    ys: np.ndarray
    rug: np.ndarray
    moves: np.ndarray
    dist: np.ndarray
    component: np.ndarray
    rug_distance: np.ndarray

    @property
    def cells(self) -> int:
        return len(self.xs)


def _geometry(grid: GridMap) -> _Geometry:
    xs, ys, index = _free_cells(grid)
    rug = grid.rug[ys, xs]
    moves = _neighbours(grid, xs, ys, index)
    dist, component = _distances(moves)
    f = len(xs)
    rug_distance = dist[:, rug].min(axis=1) if rug.any() else np.full(f, _UNREACHABLE, dtype=np.int64)
    return _Geometry(xs, ys, rug, moves, dist, component, rug_distance)


def _nominal_mdp(geo: _Geometry, cfg: BoxPushingConfig, robot: np.ndarray, goal: np.ndarray) -> TabularMDP:
    """Slip dynamics over the states s = g * F + r: intended direction, then the two adjacent
    ones (K = 3); goal states absorbing with reward 0."""
    f = geo.cells
    s_count = f * f
    terminal = robot == goal
    states = np.arange(s_count)
    dirs = (np.arange(NUM_ACTIONS)[:, None] + np.array([0, -1, 1])[None, :]) % NUM_ACTIONS  # [A, K]
    succ_cell = geo.moves[:, dirs]  # [F, A, K]
    successors = (goal[:, None, None] * f + succ_cell[robot]).astype(np.int32)  # [S, A, K]
    probabilities = np.broadcast_to(
        np.array([1.0 - cfg.slip, cfg.slip / 2.0, cfg.slip / 2.0]), successors.shape
    ).copy()
    probabilities[terminal] = np.array([1.0, 0.0, 0.0])
    successors[terminal] = states[terminal, None, None]
    successors = np.where(probabilities > 0, successors, states[:, None, None]).astype(np.int32)
    rewards = np.where(terminal[:, None], 0.0, float(cfg.step_reward)) * np.ones((1, NUM_ACTIONS))
    return TabularMDP(
        transitions=Transitions(successors, probabilities),
        rewards=rewards,
        terminal=terminal,
        action_mask=np.ones((s_count, NUM_ACTIONS), dtype=bool),
        discount=cfg.discount,
        action_names=ACTION_NAMES,
    )


def _feature_map(grid: GridMap, geo: _Geometry, robot: np.ndarray, goal: np.ndarray) -> FeatureFn:
    """phi(s, a): normalized robot and goal coordinates, the rug flag, a one-hot action; no map ids."""
    xs, ys = geo.xs, geo.ys
    sx = 1.0 / max(grid.width - 1, 1)
    sy = 1.0 / max(grid.height - 1, 1)
    state_features = np.stack(
        [xs[robot] * sx, ys[robot] * sy, xs[goal] * sx, ys[goal] * sy, geo.rug[robot].astype(np.float64)],
        axis=1,
    ).astype(np.float32)
    one_hot = np.eye(NUM_ACTIONS, dtype=np.float32)

    def features(states_: np.ndarray, actions: np.ndarray) -> np.ndarray:
        s_ = np.asarray(states_, dtype=np.int64)
        a_ = np.asarray(actions, dtype=np.int64)
        return np.concatenate([state_features[s_], one_hot[a_]], axis=1)

    return features


def _relocation(
    geo: _Geometry, robot: np.ndarray, goal: np.ndarray, terminal: np.ndarray, h: int
) -> np.ndarray:
    """The intervention's target state per state: the nearest cell safe for h steps, same goal."""
    f = geo.cells
    best = _intervention_cells(geo.dist, geo.rug_distance, h)
    target_cell = np.where(best[robot, 0] != goal, best[robot, 0], best[robot, 1])
    target = np.where(terminal, np.arange(f * f), goal * f + target_cell)
    target.setflags(write=False)
    return target


def _start_sampler(grid: GridMap, geo: _Geometry) -> tuple[np.ndarray, StartFn]:
    """Goal uniform over non-rug cells with another non-rug cell in its component; start uniform
    over the other non-rug cells of that component. Returns (goal candidates [F], sampler)."""
    f, rug, component = geo.cells, geo.rug, geo.component
    order = np.lexsort((np.arange(f), component))
    order = order[~rug[order]]
    comp_sorted = component[order]
    ncomp = int(component.max()) + 1
    comp_size = np.bincount(comp_sorted, minlength=ncomp)
    comp_offset = np.concatenate([[0], np.cumsum(comp_size)[:-1]])
    goal_ok = ~rug & (comp_size[component] >= 2)
    goal_cells = np.nonzero(goal_ok)[0]
    if goal_cells.size == 0:
        raise InputError(f"{grid.path}: map needs two connected free non-rug cells for a start and a goal")
    position = np.empty(f, dtype=np.int64)
    position[order] = np.arange(order.size) - comp_offset[comp_sorted]

    def sample_starts(rng: np.random.Generator, n: int) -> np.ndarray:
        g = goal_cells[rng.integers(0, goal_cells.size, size=n)]
        c = component[g]
        u = rng.integers(0, comp_size[c] - 1)
        u = u + (u >= position[g])
        r = order[comp_offset[c] + u]
        return g * f + r

    return goal_ok, sample_starts


def make_environment(
    grid: GridMap,
    *,
    human_horizon: int = TRUE_HORIZON,
    config: BoxPushingConfig | None = None,
    name: str | None = None,
) -> Environment:
    """Lower a parsed map to the core contract (Section VI-A-1), fully vectorized.

    Args:
        grid: The parsed map.
        human_horizon: The human's horizon h [steps] used by the relocation target.
        config: Dynamics and episode settings (defaults if omitted).
        name: Env key in results; defaults to the map's file stem.
    """
    cfg = BoxPushingConfig() if config is None else config
    if int(human_horizon) != human_horizon or human_horizon < 1:
        raise InputError(f"human horizon must be a positive integer, got {human_horizon}")
    h = int(human_horizon)
    geo = _geometry(grid)
    f = geo.cells
    robot = np.tile(np.arange(f), f)
    goal = np.repeat(np.arange(f), f)
    mdp = _nominal_mdp(geo, cfg, robot, goal)

    # True constraint set: acting while on a rug (Section VI-A-1).
    on_rug = geo.rug[robot] & ~mdp.terminal
    constraints = np.repeat(on_rug[:, None], NUM_ACTIONS, axis=1)

    target = _relocation(geo, robot, goal, mdp.terminal, h)

    def intervene(states_: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        del rng  # deterministic relocation
        return target[np.asarray(states_, dtype=np.int64)]

    goal_ok, sample_starts = _start_sampler(grid, geo)
    meta = GridMeta(
        grid=grid,
        x=geo.xs[robot],
        y=geo.ys[robot],
        x_g=geo.xs[goal],
        y_g=geo.ys[goal],
        robot_cell=robot,
        goal_cell=goal,
        cell_x=geo.xs,
        cell_y=geo.ys,
        component=geo.component,
        rug_distance=geo.rug_distance,
        goal_candidates=goal_ok,
        intervention_target=target,
        human_horizon=h,
        config=cfg,
    )
    return Environment(
        name=grid.name if name is None else name,
        mdp=mdp,
        feature_dim=FEATURE_DIM,
        features=_feature_map(grid, geo, robot, goal),
        constraints=constraints,
        intervene=intervene,
        sample_starts=sample_starts,
        max_steps=int(cfg.max_steps),
        meta=meta,
    )


def load_environment(
    name_or_path: str | os.PathLike[str],
    *,
    human_horizon: int = TRUE_HORIZON,
    config: BoxPushingConfig | None = None,
    name: str | None = None,
) -> Environment:
    """Resolve a bundled map name (``train``, ``test1`` ...) or a map file path and build its env."""
    path = resolve("box-pushing", name_or_path)
    grid = parse_map(path)
    return make_environment(
        grid, human_horizon=human_horizon, config=config, name=scenario_name(path) if name is None else name
    )
