"""highway-env on a SUMO network as a :class:`~av_clpf.worlds.driving.World` (paper Section VI-A-2).

The network is lifted by :mod:`av_clpf.worlds.road_network` (lanes :mod:`av_clpf.worlds.lane`,
the road :mod:`av_clpf.worlds.road`, motion :mod:`av_clpf.worlds.kinematics`, lane tracking
:mod:`av_clpf.worlds.tracking`), background IDM traffic that yields by SUMO's link states comes
from :mod:`av_clpf.worlds.traffic`; this module adds the ego and what the decision loop asks of
a world: place the ego, locate it on the AV graph, read o and pr, route it along the plan, and
advance one substep.

The ego (:class:`EgoVehicle`) follows the decision loop's speed command as a ceiling, with the
same layer beneath it that SUMO's speed mode gives the ego there:

* **gap keeping**: IDM's interaction term (SUMO's passenger defaults: 2.5 m minimum gap, 1 s
  headway) keeps a safe gap to a leader on its lanes ahead;
* **speed limits**: it keeps the lane limits on its route ahead (a turn's internal lanes carry
  SUMO's turning speed), braking comfortably toward a lower one, as SUMO's vehicles do;
* **junction rules**: within ``rule_distance`` of the stop line it does not enter a junction that
  appears obstructed (the o reading) or whose signal is not green for its movement (red: if it
  can stop at all; amber: if it can stop comfortably), as SUMO's right-of-way and red-light
  checks do.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
from highway_env.road.road import LaneIndex
from highway_env.vehicle.controller import ControlledVehicle

from av_clpf.core.domain import Environment
from av_clpf.errors import InputError
from av_clpf.road.network import protected_now
from av_clpf.worlds.driving import STOP_FLOOR, LoopConfig, Substep
from av_clpf.worlds.grounding import Grounding, GroundingConfig
from av_clpf.worlds.kinematics import FastKinematics
from av_clpf.worlds.road import SumoRoad
from av_clpf.worlds.road_network import (
    HighwayConfig,
    SumoRoadNetwork,
    edge_of_lane,
    network_for_file,
    start_node,
)
from av_clpf.worlds.timing import WATCH
from av_clpf.worlds.tracking import on_route_lane_update
from av_clpf.worlds.traffic import (
    RED_STATES,
    STANDING_SPEED,
    TrafficConfig,
    TrafficManager,
    collision_fault,
    has_priority_foe,
    junction_occupancy,
    link_letter,
)

EGO_COLOR = (50, 200, 0)
"""highway-env's ego green [RGB]."""


@dataclass(frozen=True)
class EgoConfig:
    """The ego's layer beneath the MDP's speed command (what SUMO's speed mode 27 does there)."""

    max_accel: float = 4.5
    """IDM's maximum acceleration a: one speed level per decision period, the MDP's accelerate;
    the most the ego ever speeds up (once a hold lets go it ramps back up to the command; it
    used to jump there within a substep) [m/s^2]."""
    comfort_decel: float = 4.5
    """IDM's comfortable deceleration b: the MDP's soft brake [m/s^2]."""
    max_decel: float = 9.0
    """Hardest braking the ego can do: the MDP's hard brake [m/s^2]."""
    min_gap: float = 2.5
    """Bumper-to-bumper gap kept at a standstill, SUMO's passenger ``minGap`` [m]."""
    time_headway: float = 1.0
    """Time gap kept behind a leader, SUMO's passenger ``tau`` [s]."""
    rule_distance: float = 30.0
    """The ego checks the junction rules (obstruction, signal) within this distance of the
    stop line [m]."""
    amber_decel: float = 4.5
    """At amber the ego stops if it can with at most this deceleration, else it goes [m/s^2]."""
    lane_change_distance: float = 60.0
    """Within this distance of the junction the ego moves to the lane its movement leaves from [m]."""
    lane_change_decel: float = 2.0
    """MOBIL's safety criterion for that move: the ego changes lanes only when neither it behind
    the target lane's leader nor the target lane's follower behind it would have to brake harder
    than this (highway-env's ``LANE_CHANGE_MAX_BRAKING_IMPOSED``); until then it keeps its lane,
    and it waits at the end of the lane rather than cross over at the stop line [m/s^2]."""
    lane_change_speed: float = 1.0
    """Lateral speed of that move, SUMO's ``maxSpeedLat`` default: the lateral controller steers at
    most ``asin(lane_change_speed / speed)`` off the target lane's direction (pure pursuit looks
    at least ``|lateral offset| / tan`` of that ahead), so a change takes ~3 s at any speed
    where a 4.5 m lookahead swung the car 0.3-0.4 rad across the lane in ~1 s at 9 m/s [m/s]."""
    lane_change_angle: float = 0.5
    """Largest such angle, reached below ``lane_change_speed / sin(angle)`` (~2 m/s); the ego
    waits for a gap where it has the room to come over at it [rad]."""

    def __post_init__(self) -> None:
        if min(self.max_accel, self.comfort_decel, self.max_decel, self.time_headway, self.amber_decel) <= 0:
            raise ValueError("accelerations and the headway must be positive")
        if min(self.min_gap, self.rule_distance, self.lane_change_distance) < 0:
            raise ValueError("distances must be >= 0")
        if min(self.lane_change_decel, self.lane_change_speed) <= 0 or not 0 < self.lane_change_angle < 1.5:
            raise ValueError("lane_change_decel and _speed must be > 0, lane_change_angle in (0, 1.5) rad")


@dataclass(frozen=True)
class HighwayWorldConfig:
    """Every setting of the highway-env AV world; ``from_overrides`` takes flat field names of any
    part, or ``{"highway": {...}, "traffic": {...}, ...}``."""

    highway: HighwayConfig = field(default_factory=HighwayConfig)
    """Network lifting, simulation frequency and screen."""
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    """Background traffic."""
    grounding: GroundingConfig = field(default_factory=GroundingConfig)
    """Continuous -> discrete thresholds (constraints, obstruction)."""
    ego: EgoConfig = field(default_factory=EgoConfig)
    """The ego's layer beneath the speed command."""
    loop: LoopConfig = field(default_factory=LoopConfig)
    """Route planning and stopping of the decision loop."""

    @staticmethod
    def from_overrides(overrides: dict[str, Any] | None) -> HighwayWorldConfig:
        """A config from a dict of overrides; unknown keys raise ValueError."""
        cfg = HighwayWorldConfig()
        if not overrides:
            return cfg
        parts = {f.name: getattr(cfg, f.name) for f in fields(cfg)}
        sub: dict[str, dict[str, Any]] = {k: {} for k in parts}
        for key, value in overrides.items():
            if key in parts and isinstance(value, dict):
                sub[key].update(value)
            elif key in parts and isinstance(value, type(parts[key])):
                parts[key] = value
            else:
                owners = [name for name, part in parts.items() if key in {f.name for f in fields(part)}]
                if not owners:
                    raise ValueError(f"unknown SumoIntersection config key {key!r}")
                sub[owners[0]][key] = value
        for name, values in sub.items():
            bad = set(values) - {f.name for f in fields(parts[name])}
            if bad:
                raise ValueError(f"unknown {name} config key(s): {', '.join(sorted(bad))}")
            parts[name] = replace(parts[name], **values)
        return HighwayWorldConfig(**parts)


def stopping_decel(speed: float, distance: float) -> float:
    """The constant deceleration that stops a car at ``speed`` within ``distance`` (at least 1 cm)
    [m/s^2]."""
    return speed * speed / (2.0 * max(distance, 1e-2))


LANE_CENTRED = 0.3
"""Within this lateral distance of its target lane's centre the ego is in that lane (no lane
change under way) [m]."""


class EgoVehicle(FastKinematics, ControlledVehicle):
    """The AV: steers along its lane-level route by pure pursuit, and follows the decision loop's
    speed command (a linear ramp over the period, the MDP's motion model; highway-env's own
    first-order speed control would brake harder at the start of a period and make every soft
    brake a hard one) as a ceiling beneath which it keeps a gap to a leader and holds at the stop
    line when the junction rules say so (module docstring)."""

    color = EGO_COLOR
    is_ego = True

    def __init__(
        self, road, position, heading=0.0, speed=0.0, target_lane_index=None, route=None, config=None
    ):
        self.lane_index = target_lane_index
        super().__init__(road, position, heading, speed, target_lane_index, speed, route)
        self.config: EgoConfig = config or EgoConfig()
        self.MAX_SPEED = 40.0
        self.stop_line: float | None = None
        """Distance to where the ego must stop this substep (waiting, or a junction rule) [m]."""
        self.stop_decel = self.config.max_decel
        """Hardest braking used to stop there [m/s^2]."""
        self.limit_factor = 1.0
        """Lane speed limits are kept times this (the AV's ``speed_limit_tolerance``) [-]."""
        self.change_speed = self.config.lane_change_speed
        self.changing = False
        """A lane change is under way (set by the world): the lateral controller steers at
        ``lane_change_speed``, and the car is on both lanes for the others."""
        self.change_from: LaneIndex | None = None
        """The lane that change started from."""
        self.change_ceiling: float | None = None
        """The highest speed at which a lane change under way ends before the lane does [m/s]."""
        self.change_angle = self.config.lane_change_angle

    def on_state_update(self) -> None:
        on_route_lane_update(self)

    def act(self, action=None) -> None:
        t = time.perf_counter()
        cfg = self.config
        self.follow_road()
        dt = 1.0 / self.road_frequency
        v = max(self.speed, 0.0)
        acc = (self.target_speed - v) / dt
        if self.stop_line is not None:
            acc = min(acc, -min(v * v / (2.0 * max(self.stop_line, STOP_FLOOR)), self.stop_decel))
        acc = min(acc, (self.speed_ceiling() - v) / dt)
        if self.change_ceiling is not None:  # coming over to its lane before it ends, braking softly
            acc = min(acc, max((self.change_ceiling - v) / dt, -cfg.comfort_decel))
        front, gap = self.road.leader(self)
        if front is not None and gap is not None:
            acc = min(acc, self.gap_keeping(front, gap))
        for other, d in self.change_leaders(front):
            acc = min(acc, self.gap_keeping(other, d))
        self.action = {
            "steering": self.steering_control(self.target_lane_index),
            "acceleration": min(max(-cfg.max_decel, acc), cfg.max_accel),
        }
        WATCH.add("ego", t)

    def speed_ceiling(self) -> float:
        """The highest speed that keeps every lane limit on the route ahead (this lane and the
        next two, :meth:`~av_clpf.worlds.road.SumoRoad.lanes_ahead`, braking at ``comfort_decel``
        toward a lower one; a turn's internal lanes carry SUMO's turning speed), times
        ``limit_factor``, as SUMO's vehicles keep them [m/s]."""
        cfg = self.config
        net = self.road.network
        key = tuple(self.lane_index)
        lane = net.get_lane(key)
        ceiling = lane.speed_limit * self.limit_factor
        ahead = self.road.lanes_ahead(self, 2)
        if not ahead:
            return ceiling
        dist = self.road.to_lane_end(self)
        for entry in ahead:
            nxt = net.get_lane(tuple(entry))
            limit = nxt.speed_limit * self.limit_factor
            ceiling = min(ceiling, float(np.sqrt(limit * limit + 2.0 * cfg.comfort_decel * max(dist, 0.0))))
            dist += nxt.length
        return ceiling

    def change_leaders(self, front) -> list[tuple[object, float]]:
        """While a lane change is under way, the car ahead on the other of its two lanes (the one
        it leaves, or the one it moves to, whichever lane tracking has not put it on) with its
        distance [m]: the ego keeps its gap to both, as the traffic of both lanes keeps theirs to
        it (:meth:`~av_clpf.worlds.road.SumoRoad.vehicles_by_lane`). Following only its own
        lane's car, the ego swerving out from behind a car standing in a queue accelerated once
        half-way over and clipped that car's corner (ingolstadt, 2 of the best agent's 6 at-fault
        collisions in 200 highway-env episodes, session 29; 4 with this). The other lane's car is
        found as MOBIL finds it (:meth:`~av_clpf.worlds.road.SumoRoad.neighbours_with_distance`,
        every lane after it too, not only the route's): a car turning off ahead of the lane it
        leaves may hold the ego back, the cautious side."""
        if not self.changing:
            return []
        own = tuple(self.lane_index)
        out = []
        for lane in (self.change_from, tuple(self.target_lane_index)):
            if lane is None or lane == own:
                continue
            other, d = self.road.neighbours_with_distance(self, lane)[:2]
            if other is not None and d is not None and other is not front:
                out.append((other, d))
        return out

    def gap_keeping(self, front, gap: float) -> float:
        """IDM's interaction term behind ``front`` at centre distance ``gap`` [m/s^2]."""
        v = max(self.speed, 0.0)
        return self.interaction(v, v - front.speed * np.cos(front.heading - self.heading), gap, front)

    def interaction(self, v: float, dv: float, gap: float, other) -> float:
        """IDM's interaction term, with this car's settings, of a car at speed ``v`` closing in at
        ``dv`` on a car ahead at centre distance ``gap``, one of the two being ``other`` [m/s^2]."""
        cfg = self.config
        wanted = cfg.min_gap + 0.5 * (self.LENGTH + other.LENGTH)
        s_star = wanted + v * cfg.time_headway + v * dv / (2.0 * np.sqrt(cfg.max_accel * cfg.comfort_decel))
        return float(cfg.max_accel * (1.0 - (max(s_star, wanted) / max(gap, 1e-2)) ** 2))

    def may_change_to(self, lane_index) -> bool:
        """MOBIL's safety criterion (``lane_change_decel``) for moving to ``lane_index`` now."""
        road, limit = self.road, -self.config.lane_change_decel
        front, d_front, rear, d_rear = road.neighbours_with_distance(self, lane_index)
        v = max(self.speed, 0.0)
        if front is not None and self.interaction(v, v - front.speed, d_front, front) < limit:
            return False
        if rear is not None:
            v_rear = max(rear.speed, 0.0)
            return self.interaction(v_rear, v_rear - v, d_rear, rear) >= limit
        return True


class HighwayWorld:
    """highway-env on a SUMO network, one ego at a time (a :class:`~av_clpf.worlds.driving.World`).

    Args:
        environment: The AV environment (its network file is lifted).
        grounding: Its discretization.
        config: The world's settings.
    """

    def __init__(self, environment: Environment, grounding: Grounding, config: HighwayWorldConfig) -> None:
        self.environment = environment
        self.g = grounding
        self.cfg = config
        av = grounding.av
        self.network: SumoRoadNetwork = network_for_file(
            grounding._network_file, config.highway, av.max_signal_phase
        )
        self.graph = grounding.graph
        check_drawable(self.network, self.graph)
        self.period = float(av.decision_period)
        self.substeps = max(1, int(round(config.highway.simulation_frequency * self.period)))
        self.substep_length = self.period / self.substeps
        self.road: SumoRoad | None = None
        self.ego: EgoVehicle | None = None
        self.traffic: TrafficManager | None = None
        self._plan: list[int] = []
        self._approach = 0
        self._crossing = False
        self._count = 0
        self._foes_cache: dict[int, frozenset] = {}
        self._seen_collisions = 0
        self._wanted_lane = None
        """The lane the ego's movement leaves from while MOBIL keeps it from moving there."""

    # -- placing and routing --------------------------------------------------------------------------
    def place(self, goal: int, approach: int, distance: float, rng: np.random.Generator) -> bool:
        t = time.perf_counter()
        net = self.network
        self.road = SumoRoad(net, np_random=rng)
        self._approach, self._crossing, self._count, self._seen_collisions = approach, False, 0, 0
        self._wanted_lane = None
        chain = self.graph.approach_edges[approach]
        at_line = distance >= float(self.graph.length[approach]) - 1e-6
        if at_line:
            lanes = net.edge_lanes[chain[-1]]
            nxt = self._plan[0] if self._plan else -1
            first = self.graph.approach_edges[nxt][0] if nxt >= 0 else None
            conn_lanes = [
                c.from_lane
                for c in net.connections.values()
                if c.from_lane in lanes and first is not None and c.to_lane[0] == start_node(first)
            ]
            lane_key = conn_lanes[0] if conn_lanes else lanes[0]
            lane = net.get_lane(lane_key)
            s = max(lane.length - EgoVehicle.LENGTH / 2 - self.cfg.loop.line_offset, 0.0)
        else:
            lane_key = net.edge_lanes[chain[0]][0]
            lane = net.get_lane(lane_key)
            s = 0.0
        ego = EgoVehicle(
            self.road,
            lane.position(s, 0.0),
            lane.heading_at(s),
            0.0,
            target_lane_index=lane_key,
            config=self.cfg.ego,
        )
        ego.road_frequency = 1.0 / self.substep_length
        ego.limit_factor = float(self.g.av.speed_limit_tolerance)
        self.ego = ego
        self.road.vehicles.append(ego)
        self.route(approach, self._plan)
        self.traffic = TrafficManager(self.road, self.cfg.traffic, rng)
        t = WATCH.add("setup", t)
        spawn = self.cfg.traffic
        for _ in range(int(np.ceil(spawn.max_vehicles / max(spawn.spawn_per_step, 1)))):
            self.traffic.spawn(ego)
        WATCH.add("traffic_spawning", t)
        return True

    def route(self, approach: int, plan: list[int], crossing: bool = False) -> None:
        """Ego route: the rest of its approach, then the movements and chains of ``plan``."""
        self._plan = list(plan)
        if crossing:
            self._crossing = True
        ego = self.ego
        if ego is None:
            return
        net = self.network
        lane = tuple(ego.lane_index)
        chain = self.graph.approach_edges[approach]
        edge = None if lane in net.connections else edge_of_lane(lane)
        if edge is None or edge not in chain:  # inside a junction of the chain: keep going
            return
        route = self._chain_lanes_from(lane, chain[chain.index(edge) :])
        for k in plan:
            k_chain = self.graph.approach_edges[k]
            conn = self.connection(route[-1], k_chain[0])
            route += [conn.lane, *self._chain_lanes_from(conn.to_lane, k_chain)]
        ego.route = route
        moving_to = tuple(ego.target_lane_index)
        ego.target_lane_index = lane
        self._lane_for_movement(moving_to)

    def connection(self, lane, to_edge: str):
        """A connection from ``lane`` (else from the nearest lane of its edge) into ``to_edge``."""
        net = self.network
        own = [c for c in net.connections_from.get(tuple(lane), []) if c.to_lane[0] == start_node(to_edge)]
        if own:
            return own[0]
        cands = [
            c
            for ln in net.edge_lanes[edge_of_lane(lane)]
            for c in net.connections_from.get(ln, [])
            if c.to_lane[0] == start_node(to_edge)
        ]
        cands.sort(key=lambda c: abs(c.from_lane[2] - lane[2]))
        return cands[0]

    def _chain_lanes_from(self, lane, edges) -> list:
        """Lane-level route from an edge lane of ``edges[0]`` along the SUMO edges ``edges``."""
        route = [tuple(lane)]
        current = tuple(lane)
        for nxt in edges[1:]:
            conn = self.connection(current, nxt)
            route += [conn.lane, conn.to_lane]
            current = conn.to_lane
        return route

    def _lane_for_movement(self, moving_to=None) -> None:
        """Near the junction, move to the lane the route's next connection leaves from, once
        MOBIL's safety criterion allows (:meth:`EgoVehicle.may_change_to`; a move already under
        way, to ``moving_to``, goes on). Until then :attr:`_wanted_lane` is that lane.

        The move used to start within ``lane_change_distance`` whatever was alongside: 5 of the 7
        at-fault collisions of the best agent on test3 (200 highway-env episodes, seed 0) were
        such moves into a car in the target lane."""
        ego, net = self.ego, self.network
        self._wanted_lane = None
        key = tuple(ego.lane_index)
        if key in net.connections or not ego.route:
            return
        lane = net.get_lane(key)
        if lane.length - self.road.coordinates(ego, key)[0] > self.cfg.ego.lane_change_distance:
            return
        for entry in ego.route:
            conn = net.connections.get(tuple(entry)) if entry[2] is not None else None
            if conn is not None and conn.from_lane[:2] == key[:2]:
                wanted = conn.from_lane
                if wanted == key or wanted == moving_to or ego.may_change_to(wanted):
                    if wanted != moving_to and wanted != key:
                        ego.changing, ego.change_from = True, key
                    ego.target_lane_index = wanted
                else:
                    self._wanted_lane = wanted
                return

    # -- reading --------------------------------------------------------------------------------------
    def locate(self) -> tuple[int, float] | None:
        """(approach, distance along it [m]) of the ego's front bumper."""
        ego, net = self.ego, self.network
        key = tuple(ego.lane_index)
        lane = net.get_lane(key)
        front = self.road.coordinates(ego, key)[0] + ego.LENGTH / 2
        if key not in net.connections and front > lane.length:
            nxt = None
            if self._crossing:  # the front is past the stop line of a crossing: in the junction
                nxt = next((tuple(e) for e in ego.route or () if e[0] == key[1] and e[2] is not None), None)
                nxt = nxt or next(iter(net.next_lanes.get(key, [])), None)
            if nxt is not None:
                key, front = nxt, front - lane.length
            else:
                front = lane.length  # waiting with the front a little past the line: still at it
        edge, pos = net.sumo_position(key, front)
        loc = self.g.locate(edge, pos)
        if loc is not None and loc[0] != self._approach:
            self._approach, self._crossing = loc[0], False
        return loc

    def speed(self) -> float:
        return float(self.ego.speed)

    def foe_links(self, approach: int) -> frozenset:
        """Links of the junction ahead that cross one of the approach's movements (SUMO
        ``foes`` bits, the same table the MDP's P(o) is grounded in), cached."""
        found = self._foes_cache.get(approach)
        if found is None:
            net = self.network
            last = self.graph.approach_edges[approach][-1]
            junction = self.graph.junction_ids[int(self.graph.to_junction[approach])]
            table = net.foes.get(junction, {})
            links = set()
            for target in self.graph.movements[approach]:
                if target < 0:
                    continue
                road = net.connection_road(last, self.graph.approach_edges[int(target)][0])
                if road is None:
                    continue
                for i in range(len(net.graph[road[0]][road[1]])):
                    bits = table.get(net.connections[(*road, i)].link_index, "")
                    links.update(j for j, b in enumerate(reversed(bits)) if b == "1")
            found = frozenset(links)
            self._foes_cache[approach] = found
        return found

    def obstructed(self, approach: int) -> bool:
        """A vehicle on a link crossing the ego's movements is inside the junction ahead, or about
        to enter it within ``obstruction_lookahead`` s and ``obstruction_distance`` m."""
        cfg = self.cfg.grounding
        foes = self.foe_links(approach)
        if not foes:
            return False
        junction = self.graph.junction_ids[int(self.graph.to_junction[approach])]
        for other, link, inside, tta in junction_occupancy(self.road, self.cfg.traffic).get(junction, ()):
            if other is self.ego or link not in foes:
                continue
            if inside:
                return True
            dist = self.road.to_lane_end(other)
            if dist <= cfg.obstruction_distance and tta <= cfg.obstruction_lookahead:
                return True
        return False

    def _next_connection(self, approach: int, next_approach: int):
        """The connection the ego takes from ``approach`` into ``next_approach`` (its own lane's
        if it has one), or None."""
        if next_approach < 0:
            return None
        net = self.network
        road = net.connection_road(
            self.graph.approach_edges[approach][-1], self.graph.approach_edges[next_approach][0]
        )
        if road is None:
            return None
        conns = [net.connections[(*road, i)] for i in range(len(net.graph[road[0]][road[1]]))]
        mine = [c for c in conns if c.from_lane == tuple(self.ego.lane_index)]
        return (mine or conns)[0]

    def signal(self, conn) -> str | None:
        """The signal letter of a traffic-light connection now, None without a signal."""
        return self.network.tls_state(conn.tls, conn.tl_index, self.road.time) if conn.tls else None

    def protected(self, approach: int, next_approach: int) -> bool:
        """pr now: the movement's SUMO link is M/O, or its signal shows green."""
        nxt = next_approach if next_approach >= 0 else self.g.default_approach(approach)
        conn = self._next_connection(approach, nxt)
        if conn is None:
            return bool(self.graph.protection[approach] >= 0.5)
        return protected_now(self.signal(conn) or conn.state)

    # -- simulating -----------------------------------------------------------------------------------
    def _hold(self) -> float | None:
        """Distance to the stop line where the junction rules keep the ego from entering, or
        where it waits to move to its movement's lane (:meth:`_lane_for_movement`), or None."""
        hold = self._hold_at_decision()
        hold = hold if hold is not None else self._hold_contracted()
        return hold if hold is not None else self._hold_for_lane()

    def _hold_for_lane(self) -> float | None:
        """While the ego waits for a gap into the lane its movement leaves from (trying again
        each substep), the distance to where it stops for it, with room to come over before its
        lane ends, if it can stop there, else at the end, or None."""
        if self._wanted_lane is None:
            return None
        self._lane_for_movement()
        if self._wanted_lane is None:
            return None
        ego, cfg = self.ego, self.cfg.ego
        to_end = self.road.to_lane_end(ego)
        if to_end > cfg.rule_distance:
            return None
        v = max(ego.speed, 0.0)
        # the room to come over at lane_change_angle, with half as much again to spare
        room = abs(self.road.coordinates(ego, self._wanted_lane)[1]) / np.sin(cfg.lane_change_angle)
        for stop in (to_end - 1.5 * room, to_end - self.cfg.loop.line_offset):
            if stop >= 0 and stopping_decel(v, stop) <= cfg.max_decel:
                return stop
        return None

    def _track_change(self) -> None:
        """Each substep: whether the ego is still coming over to its target lane
        (:attr:`EgoVehicle.changing`, until within :data:`LANE_CENTRED` of its centre or on a
        junction's lane), and near the end of its own lane the highest speed at which it is over
        before the end (at least the speed below which the change's angle is
        ``lane_change_angle``; :attr:`EgoVehicle.change_ceiling`)."""
        ego, net, cfg = self.ego, self.network, self.cfg.ego
        ego.change_ceiling = None
        if not ego.changing:
            return
        target = tuple(ego.target_lane_index)
        lateral = abs(self.road.coordinates(ego, target)[1])
        if target in net.connections or tuple(ego.lane_index) in net.connections or lateral < LANE_CENTRED:
            ego.changing = False
            return
        to_end = self.road.to_lane_end(ego)
        if to_end <= cfg.rule_distance:
            slow = cfg.lane_change_speed / np.sin(cfg.lane_change_angle)
            avail = to_end - self.cfg.loop.line_offset
            ego.change_ceiling = float(max(slow, avail * cfg.lane_change_speed / lateral))

    def _hold_at_decision(self) -> float | None:
        """:meth:`_hold` at the junction that ends the approach (the MDP's decision there)."""
        ego, net, cfg = self.ego, self.network, self.cfg.ego
        key = tuple(ego.lane_index)
        conn = net.connections.get(key)
        if conn is not None:
            return self._hold_straddling(conn)
        approach = self._approach
        edge = edge_of_lane(key)
        if edge != self.graph.approach_edges[approach][-1]:
            return None
        to_line = self.road.to_lane_end(ego)
        if to_line > cfg.rule_distance:
            return None
        v = max(ego.speed, 0.0)
        needed = stopping_decel(v, to_line)
        if self.obstructed(approach) and needed <= cfg.max_decel:
            return max(to_line - self.cfg.loop.line_offset, 0.0)
        conn = self._next_connection(approach, self._plan[0] if self._plan else -1)
        letter = self.signal(conn) if conn is not None else None
        if letter is not None and not protected_now(letter):
            limit = cfg.amber_decel if letter in "yY" else cfg.max_decel
            if needed <= limit:
                return max(to_line - self.cfg.loop.line_offset, 0.0)
        return None

    def _hold_straddling(self, conn) -> float | None:
        """0 (stay) while the ego stands across the stop line of ``conn``'s junction (its centre
        on the connection lane, its rear not yet over the line) and the junction rules say wait,
        else None.

        The decision loop's wait in the stop-line bin stops the ego a metre or more past the line
        (the bin is metres long: from 4.5 m/s at 6 m/s^2 it rolls 1.7 m), and lane tracking puts
        it on the connection lane once its centre is within 0.5 m of the line, and the rules were
        skipped "inside the junction": at the next go the ego pulled out from its stop in front
        of a priority car (2 of the 5 at-fault collisions of the best agent on test3, seed 1). As
        at the line, such an ego still waits while the junction appears obstructed or its signal
        is not green; once moving (:data:`~av_clpf.worlds.traffic.STANDING_SPEED`) it is crossing.
        """
        ego = self.ego
        past = self.road.coordinates(ego, conn.lane)[0] + ego.LENGTH / 2
        if past >= ego.LENGTH or ego.speed >= STANDING_SPEED:
            return None
        edge = edge_of_lane(conn.from_lane)
        approach = self.g.edge_approach.get(edge)  # the loop may already count the next one
        if approach is None or self.graph.approach_edges[approach][-1] != edge:
            return None
        letter = self.signal(conn)
        if self.obstructed(approach) or (letter is not None and not protected_now(letter)):
            return 0.0
        return None

    def _hold_contracted(self) -> float | None:
        """Distance to the stop line of the next junction on the route, where the ego is not yet
        on the edge that ends there, if the rules say wait, else None.

        The rules at the line (:meth:`_hold_at_decision`) are checked on the approach's last
        edge only, and some are shorter than a stop: at 9 m/s the ego came off the previous
        junction onto a 5 m edge and drove through its yielding link in front of a priority car
        (3 at-fault collisions at one such junction of test3 in 300 episodes of the best agent).
        So within ``rule_distance`` along its route, if it can stop at ``max_decel``, the ego
        already keeps them there: at the junction that ends an approach, the obstruction and
        the signal; at one the AV graph contracts (inside an approach: the MDP decides nothing
        there) it yields as traffic does (:func:`~av_clpf.worlds.traffic.has_priority_foe`, and
        at a red or amber signal)."""
        ego, net, cfg = self.ego, self.network, self.cfg.ego
        dist = self.road.to_lane_end(ego)
        conn = None
        for entry in self.road.lanes_ahead(ego, 3):
            conn = net.connections.get(entry)
            if conn is not None:
                break
            dist += net.get_lane(entry).length
        if conn is None or dist > cfg.rule_distance:
            return None
        edge = edge_of_lane(conn.from_lane)
        approach = self.g.edge_approach.get(edge)
        if approach is None or (approach == self._approach and edge == edge_of_lane(tuple(ego.lane_index))):
            return None  # off the graph, or at the line: _hold_at_decision's
        v = max(ego.speed, 0.0)
        needed = stopping_decel(v, dist)
        if needed > cfg.max_decel:
            return None
        letter = link_letter(net, conn, self.road.time)
        if self.graph.approach_edges[approach][-1] == edge:
            red = bool(conn.tls) and not protected_now(letter)
            wait = self.obstructed(approach) or (red and (letter not in "yY" or needed <= cfg.amber_decel))
        else:
            wait = letter in RED_STATES or has_priority_foe(self.road, ego, conn, self.cfg.traffic)
        return max(dist - self.cfg.loop.line_offset, 0.0) if wait else None

    def substep(self, command: float, stop_line: float | None, stop_decel: float) -> Substep:
        t = time.perf_counter()
        ego = self.ego
        hold = self._hold()
        ego.target_speed = float(command)
        if hold is not None and (stop_line is None or hold < stop_line):
            ego.stop_line, ego.stop_decel = hold, self.cfg.ego.max_decel
        else:
            ego.stop_line, ego.stop_decel = stop_line, stop_decel
        WATCH.add("ego", t)
        self._track_change()
        self.road.act()
        self.road.step(self.substep_length)
        t = time.perf_counter()
        collision = fault = False
        for a, b in self.road.collisions[self._seen_collisions :]:
            if ego is a or ego is b:
                other = b if ego is a else a
                collision = True
                fault |= collision_fault(ego, other, self.network)
        self._seen_collisions = len(self.road.collisions)
        collision |= bool(ego.crashed)
        t = WATCH.add("collisions", t)
        self._count += 1
        if self._count % self.substeps == 0:
            self.traffic.update(ego)
            WATCH.add("traffic_spawning", t)
        return Substep(float(ego.speed), collision, fault, False)

    def remove(self) -> None:
        """Nothing to do: the next :meth:`place` builds a fresh road."""


def check_drawable(network: SumoRoadNetwork, graph) -> None:
    """Every approach edge of the AV graph is a highway-env road and every movement and chain
    link a connection road; else :class:`~av_clpf.errors.InputError` naming the first gap."""
    where = str(graph.source)
    for k, chain in enumerate(graph.approach_edges):
        for edge in chain:
            if edge not in network.edge_lanes:
                raise InputError(
                    f"{where}: edge {edge} has no lane highway-env can draw (passenger, >= "
                    f"min_lane_width wide)"
                )
        links = list(zip(chain[:-1], chain[1:], strict=True))
        links += [(chain[-1], graph.approach_edges[int(t)][0]) for t in graph.movements[k] if t >= 0]
        for a, b in links:
            if network.connection_road(a, b) is None:
                raise InputError(f"{where}: connection {a} -> {b} has no drawable lane in highway-env")


__all__ = [
    "EGO_COLOR",
    "EgoConfig",
    "EgoVehicle",
    "HighwayWorld",
    "HighwayWorldConfig",
    "check_drawable",
    "stopping_decel",
]
