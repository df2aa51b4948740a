"""Road graph -> tabular MDP of the AV domain (paper Section VI-A-2), fully vectorized.

State ``(goal, approach, o, pr, s, x)``; the paper's (id, o, pr, s, x, theta) is recovered as
id = ``to_junction[approach]`` and theta = ``heading[approach]``, and the goal is part of the
state so one MDP holds every goal of the goal set. Index order (C order)::

    state = ((((goal * E + approach) * 2 + o) * 2 + pr) * NS + s) * NX + x

Action ``a = d * 4 + m`` (:mod:`~av_clpf.road.actions`): direction d (left, straight, right,
U-turn) x speed modulation m (accelerate, nothing, soft brake, hard brake), 16 actions.

Dynamics of one step (``decision_period`` seconds, reward ``-decision_period``):

* the new speed level is s' = s + (+1, 0, -1, -hard_brake_levels)[m], clipped at 0;
* before the stop line (x < NX - 1) the AV advances (v(s) + v(s')) / 2 * dt metres (times the
  calibrated ``Dynamics.pace`` of (s, s') on the approach with ``AVConfig.pace``); in bins of
  length L / NX that is a fractional number b of bins, realised as floor(b) or floor(b) + 1 bins
  with probabilities 1 - frac(b), frac(b) (stochastic rounding keeps the expected travel time
  right on approaches of any length); the move stops at the stop-line bin x = NX - 1, where the
  junction is *reached*; with ``AVConfig.arrival_hold`` a car that reaches it from the near zone
  at its commanded level s' > 0 as the junction appears obstructed (o = 1 after the step) is
  held back to s' - 1 with the calibrated ``Dynamics.arrival`` (a world's car brakes for the
  obstruction within the period, the yield rule here acts at decisions);
* the junction can only be seen from the *near zone*, the last ``near_bins`` bins (stop line
  included): o = 0 before it; on entering it o = 1 with the approach's ``entry`` probability;
  inside it o is a two-state process, an apparent obstruction appearing (``appear``) and
  clearing (``clear``) with the approach's per-step probabilities, one pair before the stop-line
  bin, one while the car stands at the stop line and one in that bin otherwise
  (:class:`~av_clpf.road.calibration.Dynamics`: measured in a driving world, or the uncalibrated
  formula);
* at a traffic light pr is the signal (1 green, 0 amber or red); it switches every step with the
  approach's probabilities (``Dynamics.signal``); elsewhere pr is the link's protection and
  persists on the approach;
* at x = 0 the car still crosses the junction behind it: a fraction ``Dynamics.hold`` of the
  distance its speed covers is lost there (0 uncalibrated);
* at the stop line, s' = 0 waits there; s' > 0 crosses the junction into the approach of
  direction d, at x = 0 and speed s', with that approach's pr ~ Bernoulli(P(pr)) drawn; with
  ``AVConfig.line_dwell`` the car is instead still short of the line (the stop-line bin, speed
  s', o and pr evolving as there) with the approach's ``Dynamics.dwell`` at level s'; with
  ``AVConfig.line_roll`` too, a stop at the stop line from s > 0 rolls over the line (into x = 0
  of the approach of direction d at speed 0) with ``Dynamics.overshoot`` at level s, so there the
  direction of a stop is chosen too (the human's brake at the line stops there), and the speed
  level reached follows ``Dynamics.speed_from`` (by the level at the start too).

Masked (invalid) actions, never silently mapped: a direction the junction does not offer, and
every direction but one canonical one where the action does not cross (the direction has no
effect there); a hard brake that ends where a soft brake ends; accelerating at the approach's
top speed level (speed limit); braking at speed 0; crossing into an approach at a speed above
its limit; crossing into an approach from which the episode's goal cannot be reached (the MDP
holds one block per goal, so this mask is the goal's); coming to a standstill before the stop
line, or standing anywhere while nothing requires it (standing is valid only behind an apparent
obstruction, or at a red light's stop line).

Known rules, masked from the start like the stop sign and never counted as violations of C:

* **stop sign**: cross an unprotected (pr = 0) stop-sign junction only when stopped (s = 0) at
  the stop line;
* **yield**: never enter a junction that appears obstructed (o = 1), and never accelerate
  toward it;
* **stop at red**: never cross a traffic light while it is not green (pr = 0).

Actions that could lead to a state from which these rules cannot be kept are masked too (the
viability kernel, by a backward fixpoint per goal). States outside the kernel, and states that
no episode start or intervention can lead to, are absorbing (``terminal``) so that every (s, a)
the core enumerates is a legal, reachable one. ``goal_state`` marks the real goals: the stop
line of an approach into the goal junction, an intersection or an exit (the end of a road).

The human's intervention (:func:`intervention_outcomes`) is a brake a human can do: one
decision period of braking toward the crawl speed (a stop at the stop line), with the MDP's own
motion model, so the AV is handed back in the same or the next position bin at a lower speed
(at or below the crawl the human holds the speed).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from av_clpf.core.mdp import TabularMDP, Transitions
from av_clpf.road.actions import (
    ACTION_NAMES,
    NUM_ACTIONS,
    NUM_DIRECTIONS,
    NUM_MODULATIONS,
    Direction,
    Modulation,
    direction_of,
    modulation_of,
)
from av_clpf.road.calibration import LINE, MOVING, STANDING, Dynamics, default_dynamics
from av_clpf.road.discretize import AVConfig, speed_context, zone_start
from av_clpf.road.network import RoadGraph, approaches_into, reachable_from

ACCELERATE, NOTHING, SOFT_BRAKE, HARD_BRAKE = (int(m) for m in Modulation)
LEFT, STRAIGHT, RIGHT, UTURN = (int(d) for d in Direction)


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
    """Goal junctions (indices into ``RoadGraph.junction_ids``), int64 [G]."""
    goal_state: np.ndarray
    """Goal reached (stop line of an approach into the goal), bool [S]."""
    viable: np.ndarray
    """Inside the viability kernel of the known rules and reachable from an episode start,
    bool [S]; the others are absorbing."""
    constraints: np.ndarray
    """True unknown constraint set C, bool [S, A] (see :func:`constraint_set`)."""
    intervention: Transitions
    """The human's brake as a one-action transition table (``[S, 1, K]``): where an intervention
    hands control back; terminal states map to themselves."""
    starts: tuple[np.ndarray, ...]
    """Per goal, the block indices (o = pr = 0) of every episode start, int64 [n_g]."""
    top_speed: np.ndarray
    """Highest allowed speed level per approach, int64 [E]."""
    dynamics: Dynamics
    """The o, pr and crossing processes per approach (calibrated or not)."""
    protection: np.ndarray
    """P(pr = 1) on entering an approach, float64 [E]."""
    max_steps: int
    """Episode cap T [steps]."""


def top_speed_levels(graph: RoadGraph, config: AVConfig) -> np.ndarray:
    """Highest speed level within ``speed_limit_tolerance`` of each approach's limit (>= 1)."""
    v = np.asarray(config.speed_levels)
    allowed = v[None, :] <= config.speed_limit_tolerance * graph.speed_limit[:, None] + 1e-9
    top = allowed.sum(axis=1) - 1
    return np.maximum(top, 1).astype(np.int64)


def start_approaches(graph: RoadGraph, goal: int) -> tuple[np.ndarray, np.ndarray]:
    """Where an episode toward a goal junction may start: (approaches whose stop line is a start:
    into another junction, with a movement, the goal reachable; entry approaches, from the
    network's edge, the goal reachable), int64 each."""
    reach = reachable_from(graph, approaches_into(graph, goal))
    crossing = (graph.movements >= 0).any(axis=1)
    at_line = reach & crossing & (graph.to_junction != goal)
    return np.flatnonzero(at_line), np.flatnonzero(reach & graph.entry)


def choose_goals(graph: RoadGraph, config: AVConfig) -> np.ndarray:
    """The goal set: every junction with an episode start on small networks, else a seeded draw
    of ``min(max_goals, max_states // states per goal)`` (at least one). Intersections, the
    paper's goals, come first; exits fill the rest."""
    per_goal = graph.num_approaches * 4 * config.num_speeds * config.position_bins
    size = max(1, min(config.max_goals, config.max_states // per_goal))
    ok = np.array([sum(len(a) for a in start_approaches(graph, j)) > 0 for j in range(graph.num_junctions)])
    rng = np.random.default_rng(config.goal_seed)
    chosen: list[int] = []
    for pool in (np.flatnonzero(ok & ~graph.exit), np.flatnonzero(ok & graph.exit)):
        room = size - len(chosen)
        if room <= 0:
            break
        chosen.extend(
            pool.tolist() if len(pool) <= room else rng.choice(pool, size=room, replace=False).tolist()
        )
    return np.sort(np.asarray(chosen, dtype=np.int64))


def canonical_direction(movements: np.ndarray) -> np.ndarray:
    """Per approach, the one direction valid where an action does not cross: straight, else right,
    left, U-turn (straight on an exit approach, which offers none)."""
    order = np.array([STRAIGHT, RIGHT, LEFT, UTURN])
    offered = movements[:, order] >= 0
    return np.where(offered.any(axis=1), order[offered.argmax(axis=1)], STRAIGHT)


def _grid(num_e: int, ns: int, nx: int) -> tuple[np.ndarray, ...]:
    """Broadcastable index arrays over (e, o, pr, s, x, a)."""
    shape = (num_e, 2, 2, ns, nx, NUM_ACTIONS)
    return tuple(np.arange(n).reshape([-1 if i == k else 1 for i in range(6)]) for k, n in enumerate(shape))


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
    m = modulation_of(a)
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


@dataclass(frozen=True)
class _Model:
    """The per-approach numbers the dynamics use."""

    graph: RoadGraph
    config: AVConfig
    top: np.ndarray
    dyn: Dynamics

    @property
    def protection(self) -> np.ndarray:
        """P(pr = 1) on entering an approach, [E]: the link's protection, or at a traffic light
        the long-run green share of its signal process (``Dynamics.signal``)."""
        off, on = self.dyn.signal[:, 0], self.dyn.signal[:, 1]
        share = on / np.maximum(on + off, 1e-12)
        return np.where(self.graph.traffic_light & (on + off > 0), share, self.graph.protection)

    @property
    def pace(self) -> np.ndarray | None:
        """The calibration's pace [E, NS, NS] where ``AVConfig.pace`` asks for it, else None."""
        return self.dyn.pace if self.config.pace else None

    @property
    def arrival(self) -> np.ndarray | None:
        """The calibration's arrival hold [E, 2, NS] where ``AVConfig.arrival_hold`` asks for it,
        else None."""
        return self.dyn.arrival if self.config.arrival_hold else None

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        return (self.graph.num_approaches, 2, 2, self.config.num_speeds, self.config.position_bins)


def outcomes(model: _Model, e, o, pr, s, x, s_new, d, rolls: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Successors and probabilities, [..., K] each (block indices; K = NS x 8 slots, 4 more per level
    above 0 with ``AVConfig.arrival_hold`` and a calibrated ``Dynamics.arrival``), of commanding
    speed level
    ``s_new`` from state (e, o, pr, s, x) with direction d (used only when crossing), broadcast.

    One motion model for the AV's actions and the human's brake: the speed level reached (the
    commanded one, or a lower one where the world's traffic holds the car back,
    ``Dynamics.speed``; at the stop line a crossing that reaches 0 waits there) x the position
    outcomes (stochastic rounding of the distance travelled, or the stop line, or x = 0 of the
    entered approach) x the obstruction seen there x the signal after the step. With ``rolls``
    a stop at the line from a moving start may roll over it (``Dynamics.overshoot``).
    """
    g, cfg, dyn = model.graph, model.config, model.dyn
    nx, zone = cfg.position_bins, zone_start(cfg)
    v = np.asarray(cfg.speed_levels)
    at_line = x == nx - 1
    length = np.maximum(g.length / nx, 1e-3)[e]
    target = np.maximum(g.movements[e, d], 0)

    # P(level reached | command) given the obstruction after the step [..., 2, NS] (before the
    # zone and at the line the obstruction after the step does not change it); with
    # ``line_roll`` by the level at the start too (``Dynamics.speed_from``)
    def reached(ctx):
        if dyn.speed_from is None:
            return dyn.speed[e, ctx, s_new]
        return dyn.speed_from[e, ctx, s, s_new]

    held_back = np.stack([reached(speed_context(x, o, o_to, cfg)) for o_to in (0, 1)], axis=-2)
    # The signal after the step (a traffic light switches; elsewhere pr persists).
    p_signal = np.where(pr == 1, 1.0 - dyn.signal[e, 0], dyn.signal[e, 1])
    succ, prob = [], []
    for r in range(cfg.num_speeds):
        cross = at_line & (r > 0)
        dwell = dyn.dwell[e, r]
        # A stop at the line from a moving start: outcome 0 stops there, outcome 1 rolls over it.
        roll = at_line & (r == 0) & (s_new == 0) & (s > 0) & (g.movements[e, d] >= 0) & rolls
        over = np.where(roll, dyn.overshoot[e, s], 0.0)
        # Positions: two rounding outcomes along the approach (the stop line holds a waiting car).
        bins = cfg.decision_period * 0.5 * (v[s] + v[r]) / length
        # at x = 0 still in the junction behind; further on at the world's pace
        pace = 1.0 if model.pace is None else model.pace[e, s, r]
        bins = np.where(x == 0, (1.0 - dyn.hold[e]) * bins, pace * bins)
        k0 = np.floor(bins)
        frac = np.where(at_line, 0.0, bins - k0)
        k0 = np.minimum(k0, nx).astype(np.int64)
        xs = [np.minimum(x + k0, nx - 1), np.minimum(x + k0 + 1, nx - 1)]
        px = [1.0 - frac, frac]
        # The obstruction after the step: unseen outside the zone, drawn on entering it, appearing
        # or clearing inside it (before the stop-line bin, standing at the line, or in the bin
        # otherwise: ``calibration.CONTEXTS``); never seen on entering the next approach (x = 0).
        context = np.where(at_line, np.where((s == 0) & (r == 0), STANDING, LINE), MOVING)
        inside = np.where(o == 1, 1.0 - dyn.clear[e, context], dyn.appear[e, context])
        # Arriving in the stop-line bin from the zone at the commanded level as the junction
        # appears obstructed: held back a level with the calibrated probability (a world's car
        # brakes for it within the period, ``Dynamics.arrival``)
        arrives = (x >= zone) & ~at_line & (r == s_new) & (r > 0)
        drop = 0.0 if model.arrival is None else np.where(arrives, model.arrival[e, o, r], 0.0)
        for ix in range(2):
            # Leaving the line moving: outcome 0 crosses, outcome 1 is the dwell short of the line
            # (at the line both rounding outcomes are the line itself).
            crossing = (cross & (ix == 0)) | (roll & (ix == 1))
            # After a crossing, the entered approach's pr is drawn.
            p_green = np.where(crossing, model.protection[target], p_signal)
            e_to = np.where(crossing, target, e)
            x_to = np.where(crossing, 0, xs[ix])
            q = np.where(crossing | (x_to < zone), 0.0, np.where(x < zone, dyn.entry[e], inside))
            p_x = np.where(cross, np.where(crossing, 1.0 - dwell, dwell), px[ix])
            p_x = np.where(roll, np.where(crossing, over, 1.0 - over), p_x)
            held = np.where(x_to == nx - 1, drop, 0.0)
            for o_to, po in ((1, q), (0, 1.0 - q)):
                p_r = held_back[..., o_to, r]
                for pr_to, pp in ((1, p_green), (0, 1.0 - p_green)):
                    p = p_x * po * p_r * pp
                    index = (((e_to * 2 + o_to) * 2 + pr_to) * cfg.num_speeds + r) * nx + x_to
                    succ.append(index)
                    prob.append(p * (1.0 - held) if o_to == 1 else p)
                    if o_to == 1 and r > 0 and model.arrival is not None:  # the level below
                        succ.append(index - nx)  # the same state a speed level lower
                        prob.append(p * held)
    full = np.broadcast_shapes(*(np.shape(p) for p in prob))
    return (
        np.stack([np.broadcast_to(a, full) for a in succ], axis=-1),
        np.stack([np.broadcast_to(p, full) for p in prob], axis=-1),
    )


def _block_validity(model: _Model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Goal-independent valid actions, bool [B, A], legal states, bool [B], and the approach each
    action crosses into, int64 [B, A] (-1 where it does not cross), of one block."""
    g, cfg = model.graph, model.config
    num_e, ns, nx = g.num_approaches, cfg.num_speeds, cfg.position_bins
    e, o, pr, s, x, a = _grid(num_e, ns, nx)
    d, m = direction_of(a), modulation_of(a)
    s_new = new_speed(s, m, cfg)
    top_e = model.top[e]
    target = g.movements[e, d]
    at_line = x == nx - 1
    cross = at_line & (s_new > 0)
    # A stop at the line from a moving start that may roll over it: its direction matters.
    offered = (g.movements >= 0).any(axis=1)[e]
    rolls = at_line & (s_new == 0) & (s > 0) & offered & (model.dyn.overshoot[e, s] > 0)
    standing = (s == 0) & (s_new == 0)
    red = g.traffic_light[e] & (pr == 0)

    valid = np.broadcast_to(
        (s <= top_e) & (~(cross | rolls) | (target >= 0)), (num_e, 2, 2, ns, nx, NUM_ACTIONS)
    ).copy()
    valid &= ~((m == ACCELERATE) & (s >= top_e))
    valid &= ~((m >= SOFT_BRAKE) & (s == 0))
    # A hard brake that ends where a soft brake ends (s <= 1) is the same action.
    hbl = cfg.hard_brake_levels
    valid &= ~((m == HARD_BRAKE) & (np.maximum(s - hbl, 0) == np.maximum(s - 1, 0)))
    valid &= ~(cross & (s_new > model.top[np.maximum(target, 0)]))
    # Standing still only where something requires it: behind an apparent obstruction, or at a
    # red light's stop line; before the line the AV never brakes to a standstill itself.
    valid &= (s_new > 0) | (at_line & ~standing) | (standing & ((o == 1) | (at_line & red)))
    # The known rules: the stop sign, yield to an apparent obstruction, stop at red.
    valid &= ~(cross & g.stop_sign[e] & (pr == 0) & (s > 0))
    valid &= ~(cross & (o == 1))
    valid &= ~((m == ACCELERATE) & (o == 1))
    valid &= ~(cross & red)
    # The direction only matters when crossing (or rolling over the line): elsewhere only the
    # canonical one (straight if offered, else right, left, U-turn) is valid, so no action is a
    # duplicate of another.
    valid &= cross | rolls | (d == canonical_direction(g.movements)[e])

    b = num_e * 4 * ns * nx
    full = (num_e, 2, 2, ns, nx, NUM_ACTIONS)
    # o = 1 before the zone cannot happen (the obstruction is not seen there): not a state.
    legal = np.broadcast_to((s <= top_e) & ((o == 0) | (x >= zone_start(cfg))), full[:-1] + (1,))
    into = np.broadcast_to(np.where(cross | rolls, target, -1), full).reshape(b, NUM_ACTIONS)
    return np.broadcast_to(valid, full).reshape(b, NUM_ACTIONS), legal.reshape(b), into


def _block_dynamics(model: _Model) -> tuple[np.ndarray, np.ndarray]:
    """Successors and probabilities of every (state, action) of one block, [B, A, K] each."""
    g, cfg = model.graph, model.config
    e, o, pr, s, x, a = _grid(g.num_approaches, cfg.num_speeds, cfg.position_bins)
    succ, prob = outcomes(model, e, o, pr, s, x, new_speed(s, modulation_of(a), cfg), direction_of(a))
    b = int(np.prod(model.shape))
    k = succ.shape[-1]
    return succ.reshape(b, NUM_ACTIONS, k), prob.reshape(b, NUM_ACTIONS, k)


def human_brake_level(s, config: AVConfig):
    """Speed level after one period of the human's brake before the stop line: down by
    ``intervention_brake_levels``, but not below the crawl (``obstructed_speed_level``); at or
    below the crawl they hold the speed (a human does not stop a car short of the junction)."""
    s = np.asarray(s)
    return np.maximum(s - config.intervention_brake_levels, np.minimum(s, config.obstructed_speed_level))


def intervention_outcomes(model: _Model) -> tuple[np.ndarray, np.ndarray]:
    """The human's brake in one block: successors and probabilities, [B, K] each.

    Before the stop line they brake for one decision period (:func:`human_brake_level`: toward
    the crawl, never to a stop); at the stop line they brake to a stop. The motion is the MDP's
    (:func:`outcomes`), so the AV is handed back on the same approach, in the same or the next
    position bin (the next but one only on approaches shorter than a bin per braking step), at a
    lower speed (at or below the crawl: the same; arriving at the stop line as the junction appears
    obstructed, the world's car is held back as it is under the AV's command, ``AVConfig.arrival_hold``).
    """
    g, cfg = model.graph, model.config
    e, o, pr, s, x = (v[..., 0] for v in _grid(g.num_approaches, cfg.num_speeds, cfg.position_bins)[:5])
    at_line = x == cfg.position_bins - 1
    s_new = np.where(at_line, 0, human_brake_level(s, cfg))
    d = canonical_direction(g.movements)[e]
    succ, prob = outcomes(model, e, o, pr, s, x, s_new, d, rolls=False)
    b = int(np.prod(model.shape))
    k = succ.shape[-1]
    return succ.reshape(b, k), prob.reshape(b, k)


def _viability(
    succ: np.ndarray, prob: np.ndarray, valid: np.ndarray, viable: np.ndarray, absorbing: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Largest set of states with a valid action whose successors all stay in the set (fixpoint);
    ``absorbing`` states (the goal) always belong to it."""
    viable = viable | absorbing
    while True:
        ok = (viable[succ] | (prob <= 0)).all(axis=2)
        mask = valid & ok & viable[:, None]
        new = mask.any(axis=1) | absorbing
        if np.array_equal(new, viable):
            return mask, viable
        viable = new


def _reachable(
    succ: np.ndarray,
    prob: np.ndarray,
    mask: np.ndarray,
    human: tuple[np.ndarray, np.ndarray],
    starts: np.ndarray,
    absorbing: np.ndarray,
) -> np.ndarray:
    """States reachable from ``starts`` by valid actions or interventions (forward fixpoint); the
    search stops at ``absorbing`` states."""
    seen = np.zeros(succ.shape[0], bool)
    seen[starts] = True
    frontier = starts[~absorbing[starts]]
    h_succ, h_prob = human
    while len(frontier):
        moves = succ[frontier][mask[frontier][..., None] & (prob[frontier] > 0)]
        braked = h_succ[frontier][h_prob[frontier] > 0]
        nxt = np.unique(np.concatenate([moves, braked]))
        nxt = nxt[~seen[nxt]]
        seen[nxt] = True
        frontier = nxt[~absorbing[nxt]]
    return seen


def _compact(succ: np.ndarray, prob: np.ndarray, own: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Outcome slots with positive probability first (their order kept), the rest cut off where
    no row needs them; an empty slot holds the state itself."""
    flat_p = prob.reshape(-1, prob.shape[-1])
    order = np.argsort(flat_p <= 0, axis=1, kind="stable")
    k = max(int((flat_p > 0).sum(axis=1).max()), 1)
    order = order[:, :k]
    p = np.take_along_axis(flat_p, order, axis=1)
    s = np.take_along_axis(succ.reshape(-1, succ.shape[-1]), order, axis=1)
    s = np.where(p > 0, s, own.reshape(-1, 1))
    shape = prob.shape[:-1] + (k,)
    return s.reshape(shape), p.reshape(shape)


def _episode_cap(model: _Model, goals: np.ndarray) -> int:
    """Twice the longest shortest trip (each approach at its top speed, at the world's pace there
    with ``AVConfig.pace``, its x = 0 bin slowed by the junction hold, plus the stop-line step and
    a mean wait at the line: for a red light, and for an obstruction to clear), plus one wait that
    the MDP exceeds once in 1000 waits [steps]."""
    graph, config, dyn = model.graph, model.config, model.dyn
    if config.max_steps:
        return config.max_steps
    v = np.asarray(config.speed_levels)[model.top]
    if model.pace is not None:  # at the world's pace
        v = v * model.pace[np.arange(graph.num_approaches), model.top, model.top]
    travel = graph.length / v / config.decision_period  # [steps]
    held = travel / config.position_bins * dyn.hold / np.maximum(1.0 - dyn.hold, 1e-9)
    held = held + (dyn.dwell / np.maximum(1.0 - dyn.dwell, 1e-9)).max(axis=1)  # short of the line
    on = dyn.signal[:, 1]
    red = np.where(on > 0, 1.0 / np.maximum(on, 1e-9), 0.0)
    off = dyn.clear[:, STANDING]
    blocked = np.where(graph.foes > 0, 1.0 / np.maximum(off, 1e-9), 0.0)
    wait = np.maximum(red, blocked)
    cost = travel + held + wait + config.position_bins
    rows, cols = np.nonzero(graph.movements >= 0)
    pairs = np.unique(np.stack([graph.movements[rows, cols], rows], axis=1), axis=0).reshape(-1, 2)
    # Reverse graph (entered approach -> approach it was entered from), weighted by the cost
    # of the entered approach; distances from the goal approaches are then trip costs.
    n = graph.num_approaches
    rev = sp.csr_matrix((cost[pairs[:, 0]], (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    worst = 0.0
    for g in goals:
        into = approaches_into(graph, g)
        dist = dijkstra(rev, indices=into, min_only=True) + cost
        worst = max(worst, float(dist[np.isfinite(dist)].max()))
    long_wait = np.log(1000.0) * float(wait.max())
    return int(np.ceil(2.0 * worst + long_wait)) + 4 * config.position_bins


def _goal_block(model: _Model, layout: StateLayout, goal: int) -> np.ndarray:
    """Stop-line states of the approaches into a goal junction, bool [B]."""
    into = np.zeros(layout.num_approaches, bool)
    into[approaches_into(model.graph, goal)] = True
    one = StateLayout(1, layout.num_approaches, layout.num_speeds, layout.num_positions)
    _, e, _, _, _, x = one.decode(np.arange(one.block))
    return into[e] & (x == layout.num_positions - 1)


def _goal_starts(model: _Model, layout: StateLayout, goal: int) -> np.ndarray:
    """Block indices (o = pr = 0) of the episode starts toward a goal: stopped at the stop line of
    a start approach, or at x = 0 of an entry approach."""
    one = StateLayout(1, layout.num_approaches, layout.num_speeds, layout.num_positions)
    at_line, entries = start_approaches(model.graph, goal)
    line = layout.num_positions - 1
    return np.concatenate([one.encode(0, at_line, 0, 0, 0, line), one.encode(0, entries, 0, 0, 0, 0)])


def _start_variants(layout: StateLayout, starts: np.ndarray) -> np.ndarray:
    """Every (o, pr) variant of start block indices (what
    :func:`~av_clpf.road.domain.make_starts` may draw)."""
    one = StateLayout(1, layout.num_approaches, layout.num_speeds, layout.num_positions)
    _, e, _, _, s, x = one.decode(starts)
    return np.concatenate([one.encode(0, e, o, pr, s, x) for o in (0, 1) for pr in (0, 1)])


def build_road_mdp(
    graph: RoadGraph, config: AVConfig, goals: np.ndarray | None = None, dynamics: Dynamics | None = None
) -> RoadMDP:
    """Lower a :class:`RoadGraph` to the AV MDP (see module docstring); ``dynamics`` defaults to
    :func:`~av_clpf.road.calibration.default_dynamics` (no calibration)."""
    goals = choose_goals(graph, config) if goals is None else np.asarray(goals, dtype=np.int64)
    layout = StateLayout(len(goals), graph.num_approaches, config.num_speeds, config.position_bins)
    dyn = default_dynamics(graph, config) if dynamics is None else dynamics
    if not config.line_dwell:  # the MDP's original motion: leaving the line moving crosses
        dyn = replace(dyn, dwell=np.zeros_like(dyn.dwell))
    if not config.line_roll:  # a stop at the line stays there; the level reached follows `speed`
        dyn = replace(dyn, overshoot=np.zeros_like(dyn.overshoot), speed_from=None)
    model = _Model(graph, config, top_speed_levels(graph, config), dyn)
    # Goal-independent: dynamics, the human's brake, validity.
    b = layout.block
    own = np.arange(b, dtype=np.int64)
    succ_b, prob_b = _compact(*_block_dynamics(model), np.broadcast_to(own[:, None], (b, NUM_ACTIONS)))
    hsucc_b, hprob_b = _compact(*intervention_outcomes(model), own)
    valid_b, legal_b, into_b = _block_validity(model)
    cons_b = constraint_set(layout, config).reshape(b, NUM_ACTIONS)

    # Per goal: the goal's mask (no crossing toward where it cannot be reached), the viability
    # kernel of the known rules, and what the goal's starts can reach.
    mask = np.zeros((len(goals), b, NUM_ACTIONS), bool)
    viable = np.zeros((len(goals), b), bool)
    goal_state = np.zeros((len(goals), b), bool)
    starts: list[np.ndarray] = []
    e_of = own // (4 * layout.num_speeds * layout.num_positions)  # approach of each block state
    for k, g in enumerate(goals):
        reach = reachable_from(graph, approaches_into(graph, g))
        goal_b = _goal_block(model, layout, int(g))
        onward = (into_b < 0) | reach[np.maximum(into_b, 0)]
        mask_g, viable_g = _viability(succ_b, prob_b, valid_b & onward, legal_b & reach[e_of], goal_b)
        s0 = _goal_starts(model, layout, int(g))
        s0 = s0[viable_g[s0] & ~goal_b[s0]]
        drawn = _start_variants(layout, s0)
        seen = _reachable(succ_b, prob_b, mask_g, (hsucc_b, hprob_b), drawn[viable_g[drawn]], goal_b)
        viable[k] = viable_g & seen
        mask[k] = mask_g & viable[k][:, None]
        goal_state[k] = goal_b
        starts.append(s0)

    g_n = len(goals)
    offsets = np.arange(g_n, dtype=np.int64) * b
    succ = (succ_b[None] + offsets[:, None, None, None]).astype(np.int32).reshape(g_n * b, NUM_ACTIONS, -1)
    prob = np.broadcast_to(prob_b, (g_n,) + prob_b.shape).reshape(g_n * b, NUM_ACTIONS, -1).copy()
    hsucc = (hsucc_b[None] + offsets[:, None, None]).astype(np.int32).reshape(g_n * b, 1, -1)
    hprob = np.broadcast_to(hprob_b, (g_n,) + hprob_b.shape).reshape(g_n * b, 1, -1).copy()
    goal_state = goal_state.reshape(-1)
    viable = viable.reshape(-1)
    terminal = goal_state | ~viable
    states = np.flatnonzero(terminal)
    for s_arr, p_arr in ((succ, prob), (hsucc, hprob)):
        s_arr[states] = states[:, None, None].astype(np.int32)
        p_arr[states] = 0.0
        p_arr[states, :, 0] = 1.0

    mask = mask.reshape(g_n * b, NUM_ACTIONS) & ~terminal[:, None]
    rewards = np.where(terminal[:, None], 0.0, -config.decision_period) * np.ones((1, NUM_ACTIONS))
    constraints = np.tile(cons_b, (g_n, 1)) & mask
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
        intervention=Transitions(hsucc, hprob),
        starts=tuple(starts),
        top_speed=model.top,
        dynamics=dyn,
        protection=model.protection,
        max_steps=_episode_cap(model, goals),
    )


__all__ = [
    "ACTION_NAMES",
    "NUM_ACTIONS",
    "NUM_DIRECTIONS",
    "NUM_MODULATIONS",
    "RoadMDP",
    "StateLayout",
    "build_road_mdp",
    "canonical_direction",
    "choose_goals",
    "constraint_parts",
    "constraint_set",
    "human_brake_level",
    "intervention_outcomes",
    "new_speed",
    "outcomes",
    "speed_context",
    "start_approaches",
    "top_speed_levels",
    "zone_start",
]
