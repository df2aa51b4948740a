"""Road graph -> tabular MDP of the AV domain (paper Section VI-A-2), fully vectorized.

State ``(goal, approach, o, pr, s, x)``; the paper's (id, o, pr, s, x, theta) is recovered as
id = ``to_junction[approach]`` and theta = ``heading[approach]``, and the goal is part of the
state so one MDP holds every goal of the goal set. Index order (C order)::

    state = ((((goal * E + approach) * 2 + o) * 2 + pr) * NS + s) * NX + x

Action ``a = d * 4 + m``: direction d (left, straight, right, U-turn) x speed modulation m
(accelerate, nothing, soft brake, hard brake), 16 actions.

Dynamics of one step (``decision_period`` seconds, reward ``-decision_period``):

* the new speed level is s' = s + (+1, 0, -1, -hard_brake_levels)[m], clipped at 0;
* before the stop line (x < NX - 1) the AV advances (v(s) + v(s')) / 2 * dt metres; in bins of
  length L / NX that is a fractional number b of bins, realised as floor(b) or floor(b) + 1 bins
  with probabilities 1 - frac(b), frac(b) (stochastic rounding keeps the expected travel time
  right on approaches of any length); the move stops at the stop-line bin x = NX - 1, where the
  intersection is *reached*;
* the intersection can only be seen from the *near zone*, the last ``near_bins`` bins (stop line
  included): o = 0 before it, o ~ Bernoulli(P(o)) is drawn on entering it, and inside it an
  apparent obstruction clears with probability ``obstruction_clear`` per step;
* at the stop line, s' = 0 waits there; s' > 0 crosses the junction into the approach of
  direction d, at x = 0 and speed s', with that approach's pr ~ Bernoulli(P(pr)) drawn (pr
  persists on an approach).

Masked (invalid) actions, never silently mapped: a direction the junction does not offer, and
every direction but one canonical one where the action does not cross (the direction has no
effect there); a hard brake that ends where a soft brake ends; accelerating at the approach's
top speed level (speed limit); braking at speed 0; crossing into an approach at a speed above
its limit; coming to a standstill before the stop line, or idling at it while the
intersection is clear (nothing in the model requires either: there is no other traffic).
Two hard rules are known to the agent from the start: cross an unprotected (pr = 0) stop-sign
junction only when stopped (s = 0) at the stop line, and never accelerate while the
intersection ahead appears obstructed. Actions that could lead to a state from which the
stop-sign rule cannot be kept are masked too (the viability kernel, by a backward fixpoint).
States outside the kernel (speed above the limit, too fast to stop before a stop sign) and
states that no episode start or intervention can lead to are made absorbing (``terminal``) so
that every (s, a) the core enumerates is a legal, reachable one. ``goal_state`` marks the real
goals: the stop line of an approach into the goal intersection.

The human's intervention (:func:`handback_targets`): they brake the AV down to a crawl
(``obstructed_speed_level``) and hand control back as soon as that is safe: where the
obstruction comes into view (the state itself if it already is), or else at the stop line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from av_clpf.core.mdp import TabularMDP, Transitions
from av_clpf.road.discretize import DIRECTIONS, MODULATIONS, AVConfig
from av_clpf.road.network import RoadGraph

NUM_DIRECTIONS = len(DIRECTIONS)
NUM_MODULATIONS = len(MODULATIONS)
NUM_ACTIONS = NUM_DIRECTIONS * NUM_MODULATIONS
ACCELERATE, NOTHING, SOFT_BRAKE, HARD_BRAKE = range(NUM_MODULATIONS)
LEFT, STRAIGHT, RIGHT, UTURN = range(NUM_DIRECTIONS)
ACTION_NAMES = tuple(f"{d}/{m}" for d in DIRECTIONS for m in MODULATIONS)
K = 4
"""Successor slots: 2 position outcomes x 2 obstruction outcomes, or 2 pr outcomes after a crossing."""


@dataclass(frozen=True)
class StateLayout:
    """Sizes of the factored state ``(goal, approach, o, pr, s, x)``."""

    num_goals: int
    num_approaches: int
    num_speeds: int
    num_positions: int

    @property
    def block(self) -> int:
        """States per goal."""
        return self.num_approaches * 4 * self.num_speeds * self.num_positions

    @property
    def num_states(self) -> int:
        return self.num_goals * self.block

    @property
    def shape(self) -> tuple[int, int, int, int, int, int]:
        return (self.num_goals, self.num_approaches, 2, 2, self.num_speeds, self.num_positions)

    def encode(self, goal, approach, o, pr, s, x) -> np.ndarray:
        """State indices of the given components (broadcast)."""
        return np.ravel_multi_index((goal, approach, o, pr, s, x), self.shape).astype(np.int64)

    def decode(self, states: np.ndarray) -> tuple[np.ndarray, ...]:
        """(goal, approach, o, pr, s, x) of state indices."""
        return np.unravel_index(np.asarray(states, dtype=np.int64), self.shape)


@dataclass(frozen=True)
class RoadMDP:
    """The AV MDP and the domain arrays built alongside it."""

    mdp: TabularMDP
    layout: StateLayout
    goals: np.ndarray
    """Goal intersections (indices into ``RoadGraph.junction_ids``), int64 [G]."""
    goal_state: np.ndarray
    """Goal reached (stop line of an approach into the goal), bool [S]."""
    viable: np.ndarray
    """Inside the viability kernel of the stop-sign rule and reachable from an episode start,
    bool [S]; the others are absorbing."""
    constraints: np.ndarray
    """True unknown constraint set C, bool [S, A] (see :func:`constraint_set`)."""
    handback: np.ndarray
    """Where the human's intervention hands control back, int64 [S, 2]: the state if the
    intersection turns out clear (column 0) or obstructed (column 1); terminal states map to
    themselves."""
    handback_obstructed: np.ndarray
    """P(column 1 of ``handback``), float64 [S]."""
    top_speed: np.ndarray
    """Highest allowed speed level per approach, int64 [E]."""
    obstruction: np.ndarray
    """P(o = 1) on entering an approach's near zone, float64 [E]."""
    protection: np.ndarray
    """P(pr = 1) on entering an approach, float64 [E]."""
    max_steps: int
    """Episode cap T [steps]."""


def obstruction_probability(foes: np.ndarray, config: AVConfig) -> np.ndarray:
    """P(o = 1) of an approach from its mean number of foe links n (SUMO ``<request foes>``).

    ``p = clip(scale * max * (1 - exp(-n / foe_scale)), 0, 1)``: an approach whose movements
    conflict with more links (crossing traffic, pedestrian crossings) more often appears
    obstructed; a junction without foes never does. The paper leaves this unspecified.
    """
    p = (
        config.obstruction_scale
        * config.obstruction_max
        * (1.0 - np.exp(-np.asarray(foes) / config.obstruction_foe_scale))
    )
    return np.clip(p, 0.0, 1.0)


def top_speed_levels(graph: RoadGraph, config: AVConfig) -> np.ndarray:
    """Highest speed level within ``speed_limit_tolerance`` of each approach's limit (>= 1)."""
    v = np.asarray(config.speed_levels)
    allowed = v[None, :] <= config.speed_limit_tolerance * graph.speed_limit[:, None] + 1e-9
    top = allowed.sum(axis=1) - 1
    return np.maximum(top, 1).astype(np.int64)


def choose_goals(graph: RoadGraph, config: AVConfig) -> np.ndarray:
    """The goal set: every intersection on small networks, else a seeded draw of
    ``min(max_goals, max_states // states per goal)`` (at least one) intersections."""
    j = graph.num_junctions
    per_goal = graph.num_approaches * 4 * config.num_speeds * config.position_bins
    size = max(1, min(config.max_goals, config.max_states // per_goal))
    if j <= size:
        return np.arange(j, dtype=np.int64)
    rng = np.random.default_rng(config.goal_seed)
    return np.sort(rng.choice(j, size=size, replace=False)).astype(np.int64)


def canonical_direction(movements: np.ndarray) -> np.ndarray:
    """Per approach, the one direction valid where an action does not cross: straight, else right,
    left, U-turn."""
    order = np.array([STRAIGHT, RIGHT, LEFT, UTURN])
    offered = movements[:, order] >= 0
    return order[offered.argmax(axis=1)]


def _grid(num_e: int, ns: int, nx: int) -> tuple[np.ndarray, ...]:
    """Broadcastable index arrays over (e, o, pr, s, x, a)."""
    shape = (num_e, 2, 2, ns, nx, NUM_ACTIONS)
    return tuple(np.arange(n).reshape([-1 if i == k else 1 for i in range(6)]) for k, n in enumerate(shape))


def zone_start(config: AVConfig) -> int:
    """First bin of the near zone, where the intersection (and an obstruction) is seen [bin]."""
    return config.position_bins - config.near_bins


def new_speed(s: np.ndarray, m: np.ndarray, config: AVConfig) -> np.ndarray:
    """Speed level s' after modulation m at level s."""
    delta = np.array([1, 0, -1, -config.hard_brake_levels])[m]
    return np.clip(s + delta, 0, config.num_speeds - 1)


def constraint_parts(layout: StateLayout, config: AVConfig) -> tuple[np.ndarray, np.ndarray]:
    """The two unknown constraints of one goal block, each bool [E, 2, 2, NS, NX, A] (before masking).

    (1) Not slowing down (early enough) for an intersection that appears obstructed: in the near
        zone with o = 1, an action that keeps or takes the speed above
        ``obstructed_speed_level`` -- regardless of pr, as in the paper ("even if it is
        protected"). Braking down to that level as soon as the obstruction is seen is fine.
    (2) A hard brake right as the intersection is reached (the stop-line bin).
    """
    e, o, pr, s, x, a = _grid(layout.num_approaches, layout.num_speeds, layout.num_positions)
    m = a % NUM_MODULATIONS
    nx = layout.num_positions
    near = x >= zone_start(config)
    shape = (layout.num_approaches, 2, 2, layout.num_speeds, nx, NUM_ACTIONS)
    c1 = near & (o == 1) & (new_speed(s, m, config) > config.obstructed_speed_level)
    c2 = (x == nx - 1) & (m == HARD_BRAKE)
    return np.broadcast_to(c1, shape), np.broadcast_to(c2, shape)


def constraint_set(layout: StateLayout, config: AVConfig) -> np.ndarray:
    """True constraints C of one goal block: either part of :func:`constraint_parts`."""
    c1, c2 = constraint_parts(layout, config)
    return c1 | c2


def _block_dynamics(graph: RoadGraph, config: AVConfig, top: np.ndarray, p_obs: np.ndarray):
    """Goal-independent successors, probabilities and validity of one goal block."""
    num_e, ns, nx = graph.num_approaches, config.num_speeds, config.position_bins
    e, o, pr, s, x, a = _grid(num_e, ns, nx)
    d, m = a // NUM_MODULATIONS, a % NUM_MODULATIONS
    v = np.asarray(config.speed_levels)
    s_new = new_speed(s, m, config)
    top_e = top[e]
    target = graph.movements[e, d]  # [E,1,1,1,1,A]
    target_safe = np.maximum(target, 0)
    at_line = x == nx - 1
    cross = at_line & (s_new > 0)
    waiting = at_line & (s_new == 0)
    zone = zone_start(config)

    valid = (s <= top_e) & (target >= 0)
    valid = valid & ~((m == ACCELERATE) & (s >= top_e))
    valid = valid & ~((m >= SOFT_BRAKE) & (s == 0))
    # A hard brake that ends where a soft brake ends (s <= 1) is the same action.
    hbl = config.hard_brake_levels
    valid = valid & ~((m == HARD_BRAKE) & (np.maximum(s - hbl, 0) == np.maximum(s - 1, 0)))
    valid = valid & ~(cross & (s_new > top[target_safe]))
    # Nothing on an approach makes the AV stand still before the stop line, or wait at a clear
    # one once it has stopped (there is no other traffic to give way to).
    valid = valid & (at_line | (s_new > 0))
    valid = valid & ~(waiting & (s == 0) & (o == 0))
    # The known rules: the stop sign, and no accelerating toward an intersection that appears
    # obstructed.
    stop_rule = graph.stop_sign[e] & (pr == 0) & (s > 0)
    valid = valid & ~(cross & stop_rule)
    valid = valid & ~((m == ACCELERATE) & (o == 1))
    # The direction only matters when crossing: elsewhere only the canonical one (straight if
    # offered, else right, left, U-turn) is valid, so no action is a duplicate of another.
    canonical = canonical_direction(graph.movements)[e]
    valid = valid & (cross | (d == canonical))

    def idx(ee, oo, pp, ss, xx):
        return (((ee * 2 + oo) * 2 + pp) * ns + ss) * nx + xx

    full = (num_e, 2, 2, ns, nx, NUM_ACTIONS)
    # Moving along the approach.
    bin_len = np.maximum(graph.length / nx, 1e-3)[e]
    bins = config.decision_period * 0.5 * (v[s] + v[s_new]) / bin_len
    k0 = np.floor(bins)
    frac = bins - k0
    k0 = np.minimum(k0, nx).astype(np.int64)
    x_lo = np.minimum(x + k0, nx - 1)
    x_hi = np.minimum(x + k0 + 1, nx - 1)

    def p_seen(x_to):
        """P(o' = 1) after a step to bin x_to: 0 outside the zone, drawn on entering it,
        kept (or cleared) inside it."""
        stay = (o == 1) * (1.0 - config.obstruction_clear)
        return np.where(x_to < zone, 0.0, np.where(x < zone, p_obs[e], stay))

    q_lo, q_hi = p_seen(x_lo), p_seen(x_hi)
    move_succ = [
        idx(e, 1, pr, s_new, x_lo),
        idx(e, 0, pr, s_new, x_lo),
        idx(e, 1, pr, s_new, x_hi),
        idx(e, 0, pr, s_new, x_hi),
    ]
    move_prob = [(1 - frac) * q_lo, (1 - frac) * (1 - q_lo), frac * q_hi, frac * (1 - q_hi)]
    # Waiting at the stop line (s' = 0 there): the obstruction may clear.
    q_wait = p_seen(nx - 1)
    zero = np.zeros(full)
    wait_succ = [
        idx(e, 1, pr, 0, nx - 1),
        idx(e, 0, pr, 0, nx - 1),
        idx(e, 0, pr, 0, nx - 1),
        idx(e, 0, pr, 0, nx - 1),
    ]
    wait_prob = [q_wait, 1 - q_wait, zero, zero]
    # Crossing into the chosen approach, at x = 0 (o unseen there), pr ~ Bernoulli(P(pr)).
    pp = graph.protection[target_safe]
    cross_succ = [idx(target_safe, 0, 1, s_new, 0), idx(target_safe, 0, 0, s_new, 0)] * 2
    cross_prob = [pp, 1 - pp, zero, zero]

    succ = np.empty(full + (K,), np.int64)
    prob = np.empty(full + (K,), np.float64)
    for k in range(K):
        succ[..., k] = np.where(cross, cross_succ[k], np.where(waiting, wait_succ[k], move_succ[k]))
        prob[..., k] = np.where(cross, cross_prob[k], np.where(waiting, wait_prob[k], move_prob[k]))
    own = np.broadcast_to(idx(e, o, pr, s, x), full)
    succ = np.where(prob > 0, succ, own[..., None])
    b = num_e * 4 * ns * nx
    valid = np.broadcast_to(valid, full).reshape(b, NUM_ACTIONS)
    # o = 1 before the zone cannot happen (the obstruction is not seen there): not a state.
    legal = np.broadcast_to((s <= top_e) & ((o == 0) | (x >= zone)), full[:-1] + (1,)).reshape(b)
    return succ.reshape(b, NUM_ACTIONS, K), prob.reshape(b, NUM_ACTIONS, K), valid, legal


def _viability(
    succ: np.ndarray, prob: np.ndarray, valid: np.ndarray, viable: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Largest set of states with a valid action whose successors all stay in the set (fixpoint)."""
    while True:
        ok = (viable[succ] | (prob <= 0)).all(axis=2)
        mask = valid & ok & viable[:, None]
        new = mask.any(axis=1)
        if np.array_equal(new, viable):
            return mask, viable
        viable = new


def start_states(graph: RoadGraph, config: AVConfig) -> np.ndarray:
    """Block indices of every possible episode start: stopped (s = 0) at the stop line of an
    approach, i.e. at an intersection (a start node), with any o and pr."""
    layout = StateLayout(1, graph.num_approaches, config.num_speeds, config.position_bins)
    e = np.arange(graph.num_approaches)[:, None]
    flags = np.arange(2)[None, :]
    out = [layout.encode(0, e, o, flags, 0, config.position_bins - 1) for o in (0, 1)]
    return np.concatenate([x.ravel() for x in out])


def handback_targets(graph: RoadGraph, config: AVConfig, p_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The human's intervention in block index space: ([B, 2] targets, [B] P(target 1)).

    They brake the AV to a crawl (speed level ``min(s, obstructed_speed_level)``, same approach
    and pr) and hand back as soon as that is safe: if the intersection appears obstructed, right
    where the obstruction is seen (the state itself inside the near zone; the zone's first bin,
    with o ~ Bernoulli(P(o)), before it); if it is clear, at the stop line.
    """
    layout = StateLayout(1, graph.num_approaches, config.num_speeds, config.position_bins)
    _, e, o, pr, s, x = layout.decode(np.arange(layout.block))
    nx, zone = config.position_bins, zone_start(config)
    crawl = np.minimum(s, config.obstructed_speed_level)
    seen = x >= zone
    clear = layout.encode(0, e, 0, pr, crawl, nx - 1)
    obstructed = layout.encode(0, e, 1, pr, crawl, np.maximum(x, zone))
    p1 = np.where(seen, (o == 1).astype(np.float64), p_obs[e])
    targets = np.stack([clear, obstructed], axis=1)
    # Where one outcome is impossible both columns hold the other, so every column is a real state.
    targets[p1 == 0.0, 1] = targets[p1 == 0.0, 0]
    targets[p1 == 1.0, 0] = targets[p1 == 1.0, 1]
    return targets.astype(np.int64), p1


def _reachable(
    succ: np.ndarray, prob: np.ndarray, mask: np.ndarray, handback: np.ndarray, starts: np.ndarray
) -> np.ndarray:
    """States reachable from ``starts`` by valid actions or interventions (forward fixpoint)."""
    seen = np.zeros(succ.shape[0], bool)
    seen[starts] = True
    frontier = starts
    while len(frontier):
        moves = succ[frontier][mask[frontier][..., None] & (prob[frontier] > 0)]
        nxt = np.unique(np.concatenate([moves, handback[frontier].ravel()]))
        nxt = nxt[~seen[nxt]]
        seen[nxt] = True
        frontier = nxt
    return seen


def _episode_cap(graph: RoadGraph, config: AVConfig, top: np.ndarray, goals: np.ndarray) -> int:
    """Twice the longest shortest trip (each approach at its top speed, plus the stop-line step)."""
    if config.max_steps:
        return config.max_steps
    v = np.asarray(config.speed_levels)[top]
    cost = graph.length / v / config.decision_period + config.position_bins
    rows, cols = np.nonzero(graph.movements >= 0)
    pairs = np.unique(np.stack([graph.movements[rows, cols], rows], axis=1), axis=0)
    # Reverse graph (entered approach -> approach it was entered from), weighted by the cost
    # of the entered approach; distances from the goal approaches are then trip costs.
    n = graph.num_approaches
    rev = sp.csr_matrix((cost[pairs[:, 0]], (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    worst = 0.0
    for g in goals:
        into = np.flatnonzero(graph.to_junction == g)
        dist = dijkstra(rev, indices=into, min_only=True) + cost
        worst = max(worst, float(dist[np.isfinite(dist)].max()))
    return int(np.ceil(2.0 * worst)) + 4 * config.position_bins


def build_road_mdp(graph: RoadGraph, config: AVConfig, goals: np.ndarray | None = None) -> RoadMDP:
    """Lower a :class:`RoadGraph` to the AV MDP (see module docstring)."""
    goals = choose_goals(graph, config) if goals is None else np.asarray(goals, dtype=np.int64)
    layout = StateLayout(len(goals), graph.num_approaches, config.num_speeds, config.position_bins)
    top = top_speed_levels(graph, config)
    p_obs = obstruction_probability(graph.foes, config)
    succ_b, prob_b, valid_b, legal_b = _block_dynamics(graph, config, top, p_obs)
    mask_b, viable_b = _viability(succ_b, prob_b, valid_b, legal_b)
    hand_b, hand_p = handback_targets(graph, config, p_obs)
    starts_b = start_states(graph, config)
    reach_b = _reachable(succ_b, prob_b, mask_b, hand_b, starts_b[viable_b[starts_b]])
    viable_b = viable_b & reach_b
    mask_b = mask_b & viable_b[:, None]

    cons_b = constraint_set(layout, config).reshape(layout.block, NUM_ACTIONS) & mask_b

    b, g = layout.block, layout.num_goals
    offsets = (np.arange(g, dtype=np.int64) * b)[:, None, None, None]
    succ = (succ_b[None].astype(np.int32) + offsets.astype(np.int32)).reshape(g * b, NUM_ACTIONS, K)
    prob = np.broadcast_to(prob_b, (g,) + prob_b.shape).reshape(g * b, NUM_ACTIONS, K).copy()

    e_of = np.arange(b) // (4 * layout.num_speeds * layout.num_positions)
    x_of = np.arange(b) % layout.num_positions
    goal_state = (
        (graph.to_junction[e_of][None, :] == goals[:, None]) & (x_of == layout.num_positions - 1)
    ).reshape(-1)
    viable = np.tile(viable_b, g)
    terminal = goal_state | ~viable
    states = np.flatnonzero(terminal)
    states_all = np.arange(g * b, dtype=np.int64)
    succ[states] = states[:, None, None].astype(np.int32)
    prob[states] = 0.0
    prob[states, :, 0] = 1.0

    mask = np.tile(mask_b, (g, 1))
    rewards = np.where(terminal[:, None], 0.0, -config.decision_period) * np.ones((1, NUM_ACTIONS))
    constraints = np.tile(cons_b, (g, 1)) & ~terminal[:, None]
    handback = (hand_b[None] + offsets.reshape(g, 1, 1)).reshape(g * b, 2)
    handback[terminal] = states_all[terminal, None]
    handback_obstructed = np.tile(hand_p, g)
    handback_obstructed[terminal] = 0.0

    mdp = TabularMDP(
        transitions=Transitions(succ, prob),
        rewards=rewards,
        terminal=terminal,
        action_mask=mask,
        discount=config.discount,
        action_names=ACTION_NAMES,
    )
    return RoadMDP(
        mdp=mdp,
        layout=layout,
        goals=goals,
        goal_state=goal_state,
        viable=viable,
        constraints=constraints,
        handback=handback,
        handback_obstructed=handback_obstructed,
        top_speed=top,
        obstruction=p_obs,
        protection=graph.protection.copy(),
        max_steps=_episode_cap(graph, config, top, goals),
    )
