"""Continuous driving worlds <-> the discrete AV MDP (paper Section VI-A-2).

Both continuous worlds of this kit -- highway-env on SUMO geometry (:mod:`av_clpf.worlds.road_network`)
and SUMO itself in closed loop (:mod:`av_clpf.worlds.sumo_loop`) -- use this one module to

* read the discrete state ``(goal, approach, o, pr, s, x)`` off a vehicle: which approach it is
  on (from its SUMO edge, internal junction edges included), how far along it is (position bin
  x), its speed level s (nearest level), whether the junction ahead appears obstructed (o, only
  inside the near zone; the world decides what "obstructed" means, see
  :attr:`GroundingConfig.obstruction_lookahead`) and whether its movement is protected (pr);
* turn an MDP action back into a command: a target speed (the level the modulation leads to)
  and, at the stop line, the next approach (the direction's movement);
* measure the two unknown constraints in continuous state (:meth:`Grounding.violations`), the
  continuous counterparts of :func:`~av_clpf.road.mdp.constraint_set`:
  (1) speed above the crawl level (plus a tolerance) inside the near zone of a junction that
  appears obstructed, (2) a deceleration beyond a hard-braking threshold in the stop-line bin.

Nothing here depends on highway-env or libsumo; it works on SUMO edge ids and metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.road.actions import direction_of, modulation_of
from av_clpf.road.mdp import canonical_direction, human_brake_level, new_speed, zone_start
from av_clpf.road.metadata import AVMeta
from av_clpf.road.network import sumo_net


@dataclass(frozen=True)
class GroundingConfig:
    """How continuous measurements map onto the discrete state and the constraints."""

    speed_tolerance: float = 0.5
    """Constraint (1) counts a speed above ``speed_levels[obstructed_speed_level]`` plus this
    [m/s]; the same margin decides when a measured speed has reached a level."""
    hard_brake_decel: float = 6.75
    """Constraint (2) counts a deceleration above this inside the stop-line bin [m/s^2]; midway
    between a soft brake (one level per decision period, 4.5 m/s^2) and a hard brake (9 m/s^2)."""
    obstruction_lookahead: float = 2.0
    """A foe vehicle obstructs the junction when it is inside the junction or would reach it
    within this time at its current speed [s]."""
    obstruction_distance: float = 30.0
    """... and is at most this far from the junction along its lane [m]."""

    def __post_init__(self) -> None:
        if min(self.speed_tolerance, self.hard_brake_decel, self.obstruction_lookahead) <= 0:
            raise ValueError("speed_tolerance, hard_brake_decel and obstruction_lookahead must be positive")
        if self.obstruction_distance <= 0:
            raise ValueError("obstruction_distance must be positive")


@lru_cache(maxsize=4)
def _internal_edges(
    network_file: str, approach_edges: tuple[tuple[str, ...], ...]
) -> dict[str, tuple[int, str]]:
    """Internal (junction) edge id -> (approach index, the normal edge it leads into).

    Read once per network with sumolib: the ``via`` lanes of every connection between two edges
    of one approach chain, and of every movement from an approach's last edge onwards.
    """
    net = sumo_net(network_file)
    approach_of_first = {chain[0]: k for k, chain in enumerate(approach_edges)}
    out: dict[str, tuple[int, str]] = {}
    for k, chain in enumerate(approach_edges):
        nexts = list(zip(chain[:-1], chain[1:], [k] * (len(chain) - 1), strict=True))
        edge = net.getEdge(chain[-1])
        for to_edge in edge.getOutgoing():
            t = approach_of_first.get(to_edge.getID())
            if t is not None:
                nexts.append((chain[-1], to_edge.getID(), t))
        for a, b, target in nexts:
            for conn in net.getEdge(a).getOutgoing().get(net.getEdge(b), []):
                via = conn.getViaLaneID()
                while via:
                    eid = via[: via.rfind("_")]
                    out.setdefault(eid, (target, b))
                    try:
                        lane = net.getLane(via)
                        nxt = [c.getViaLaneID() or "" for c in lane.getOutgoing()]
                    except (KeyError, AttributeError):
                        break
                    via = next((v for v in nxt if v.startswith(":")), "")
    return out


class Grounding:
    """The discretization of one AV :class:`Environment`, applied to continuous measurements.

    Args:
        env: An AV environment (from :func:`av_clpf.road.load_environment`).
        config: Thresholds of the continuous constraints and of obstruction.
    """

    def __init__(self, env: Environment, config: GroundingConfig | None = None) -> None:
        if not isinstance(env.meta, AVMeta):
            raise ValueError("Grounding needs an AV environment")
        self.env = env
        self.config = config or GroundingConfig()
        self.graph = env.meta.graph
        self.road = env.meta.road
        self.av = env.meta.config
        self.layout = env.meta.layout
        g = self.graph
        self.levels = np.asarray(self.av.speed_levels)
        self.bin_length = g.length / self.layout.num_positions
        self.edge_approach: dict[str, int] = {}
        self.edge_offset: dict[str, float] = {}
        self._edge_length: dict[str, float] = {}
        self._network_file = str(env.meta.network_file or g.source)
        self._internal: dict[str, tuple[int, str]] | None = None
        lengths = self._lengths()
        for k, chain in enumerate(g.approach_edges):
            off = 0.0
            for eid in chain:
                self.edge_approach[eid] = k
                self.edge_offset[eid] = off
                off += lengths[eid]
        self.zone = zone_start(self.av)
        self.line = self.layout.num_positions - 1
        self.canonical = canonical_direction(g.movements)

    def _lengths(self) -> dict[str, float]:
        """Edge lengths of every chain edge; the chain total equals ``RoadGraph.length``."""
        net = sumo_net(self._network_file)
        for chain in self.graph.approach_edges:
            for eid in chain:
                self._edge_length[eid] = float(net.getEdge(eid).getLength())
        return self._edge_length

    # -- reading the state ---------------------------------------------------------------------
    def locate(self, edge_id: str, lane_position: float) -> tuple[int, float] | None:
        """(approach, distance from the approach's start [m]) of a vehicle, or None off the graph.

        On an internal junction edge the vehicle counts as at the start of the edge it leads
        into (inside a contracted junction: further along the same approach; inside an
        intersection: at x = 0 of the next approach), as the MDP crosses in one step.
        """
        k = self.edge_approach.get(edge_id)
        if k is not None:
            return k, self.edge_offset[edge_id] + float(lane_position)
        if edge_id.startswith(":"):
            if self._internal is None:
                self._internal = _internal_edges(self._network_file, self.graph.approach_edges)
            hit = self._internal.get(edge_id)
            if hit is not None:
                return hit[0], self.edge_offset[hit[1]]
        return None

    def position_bin(self, approach: int, distance: float) -> int:
        """Position bin x of a distance along an approach (the last bin: at the stop line)."""
        x = int(distance // self.bin_length[approach]) if self.bin_length[approach] > 0 else self.line
        return min(max(x, 0), self.line)

    def distance_to_stop_line(self, approach: int, distance: float) -> float:
        """Metres left to the approach's stop line [m]."""
        return float(self.graph.length[approach] - distance)

    def speed_level(self, speed: float) -> int:
        """The nearest speed level of a measured speed [m/s]."""
        return int(np.argmin(np.abs(self.levels - float(speed))))

    def in_near_zone(self, approach: int, distance: float) -> bool:
        """Inside the near zone, where the junction (and an obstruction) can be seen."""
        return self.position_bin(approach, distance) >= self.zone

    def at_stop_line(self, approach: int, distance: float) -> bool:
        """Inside the stop-line bin, where the junction is reached."""
        return self.position_bin(approach, distance) == self.line

    def state(
        self, goal: int, approach: int, obstructed: bool, protected: bool, speed: float, distance: float
    ) -> int:
        """The MDP state index; o is forced to 0 outside the near zone, as in the MDP."""
        x = self.position_bin(approach, distance)
        o = int(bool(obstructed) and x >= self.zone)
        s = min(self.speed_level(speed), int(self.road.top_speed[approach]))
        return int(self.layout.encode(goal, approach, o, int(bool(protected)), s, x))

    def nearest_live_state(self, state: int) -> int:
        """``state`` if the MDP acts there, else the closest state it acts in: the measured o and pr
        with lower speed levels first (then higher), and only then the other o or pr (continuous
        worlds can reach states the MDP made absorbing, e.g. too fast to stop for a stop sign)."""
        mdp = self.env.mdp
        if not mdp.terminal[state] or self.road.goal_state[state]:
            return state
        goal, e, o, pr, s, x = (int(v[0]) for v in self.layout.decode(np.array([state])))
        for oo, pp in ((o, pr), (o, 1 - pr), (1 - o, pr), (1 - o, 1 - pr)):
            for ss in [*range(s, -1, -1), *range(s + 1, self.layout.num_speeds)]:
                cand = int(self.layout.encode(goal, e, oo, pp, ss, x))
                if not mdp.terminal[cand]:
                    return cand
        return state

    def goal_reached(self, state: int) -> bool:
        """The goal's stop line is reached (the MDP's absorbing goal states)."""
        return bool(self.road.goal_state[state])

    # -- acting ----------------------------------------------------------------------------------
    def act(self, policy: np.ndarray, state: int) -> tuple[int, int]:
        """(action, state it was chosen in) under a deterministic policy, with the fallback of
        :meth:`nearest_live_state`."""
        live = self.nearest_live_state(state)
        return int(policy[live]), live

    def target_speed(self, state: int, action: int) -> float:
        """The speed the action's modulation leads to [m/s]."""
        s = int(self.layout.decode(np.array([state]))[4][0])
        m = int(modulation_of(action))
        return float(self.levels[int(new_speed(np.array([s]), np.array([m]), self.av)[0])])

    def intervention_speed(self, state: int) -> float:
        """The speed the human's brake leads to (:func:`~av_clpf.road.mdp.intervention_outcomes`):
        toward the crawl before the stop line, a stop at it [m/s]."""
        s, x = (int(v[0]) for v in self.layout.decode(np.array([state]))[4:])
        return 0.0 if x == self.line else float(self.levels[int(human_brake_level(s, self.av))])

    def may_roll(self, state: int, action: int) -> bool:
        """The action stops at the stop line from a moving start where the MDP lets such a stop
        roll over the line (``Dynamics.overshoot``, 0 without ``line_roll``): its direction is the
        route's next approach, as for a crossing."""
        _, e, _, _, s, x = (int(v[0]) for v in self.layout.decode(np.array([state])))
        if x != self.line or s == 0 or self.target_speed(state, action) > 0:
            return False
        return bool(self.road.dynamics.overshoot[e, s] > 0 and self.next_approach(e, action) >= 0)

    def next_approach(self, approach: int, action: int) -> int:
        """The approach the action's direction leads into at the junction (-1: none)."""
        return int(self.graph.movements[approach, int(direction_of(action))])

    def default_approach(self, approach: int) -> int:
        """The approach of the canonical movement (-1 on an exit approach)."""
        return int(self.graph.movements[approach, int(self.canonical[approach])])

    def predict_turn(
        self, policy: np.ndarray | None, goal: int, approach: int, o: int, pr: int, s: int
    ) -> int:
        """The approach the policy turns into at ``approach``'s stop line, from the state there
        closest to the given one in which it crosses (without a policy: the canonical movement;
        -1 on an exit approach)."""
        if policy is not None:
            top = int(self.road.top_speed[approach])
            first = min(s, top)
            speeds = [first, *range(first - 1, -1, -1), *range(first + 1, top + 1)]
            for oo, pp in ((o, pr), (0, pr), (o, 1 - pr), (0, 1 - pr)):
                for ss in speeds:
                    state = int(self.layout.encode(goal, approach, oo, pp, ss, self.line))
                    action, live = self.act(policy, state)
                    if self.env.mdp.terminal[live]:
                        continue
                    if self.target_speed(live, action) > 0:
                        nxt = self.next_approach(approach, action)
                        if nxt >= 0:
                            return nxt
        return self.default_approach(approach)

    def route_edges(self, approach: int) -> tuple[str, ...]:
        """SUMO edge ids of an approach, in driving order."""
        return self.graph.approach_edges[approach]

    def sample_trip(self, rng: np.random.Generator) -> tuple[int, int, float]:
        """(goal index, start approach, start distance along it [m]) of an episode, drawn as the
        MDP's own starts are: at the stop line, or at the start of an entry approach."""
        start = self.env.sample_starts(rng, 1)
        goal, e, _, _, _, x = (int(v[0]) for v in self.layout.decode(start))
        return goal, e, float(self.graph.length[e]) if x == self.line else 0.0

    def goal_junction(self, goal: int) -> str:
        """SUMO id of a goal intersection."""
        return self.graph.junction_ids[int(self.road.goals[goal])]

    # -- measuring ----------------------------------------------------------------------------------
    def violations(
        self, approach: int, distance: float, obstructed: bool, speed_after: float, max_decel: float
    ) -> tuple[bool, bool]:
        """The two unknown constraints over one decision period, in continuous state.

        Args:
            approach, distance: Where the period started.
            obstructed: The junction ahead appeared obstructed at the start of the period.
            speed_after: Speed at the end of the period [m/s].
            max_decel: Largest deceleration during the period (positive when braking) [m/s^2].

        Returns:
            (constraint 1 violated, constraint 2 violated).
        """
        cfg = self.config
        near = self.in_near_zone(approach, distance)
        crawl = float(self.levels[self.av.obstructed_speed_level])
        c1 = near and bool(obstructed) and float(speed_after) > crawl + cfg.speed_tolerance
        c2 = self.at_stop_line(approach, distance) and float(max_decel) > cfg.hard_brake_decel
        return c1, c2
