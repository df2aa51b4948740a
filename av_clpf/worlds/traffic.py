"""Background traffic of the highway-env AV world (paper Section VI-A-2: what makes a junction
"appear obstructed").

* **Where.** Traffic lives in a bubble around the ego (:attr:`TrafficConfig.radius`): vehicles are
  spawned on passenger edge lanes inside it (found through the lane grid, never by scanning the
  network), at least :attr:`TrafficConfig.spawn_clearance` from every other vehicle, and removed
  when they leave it, finish their route or crash. The count follows a density per km of lane.
* **Routes.** A random walk over SUMO connections, lane by lane (so every step of a route is a
  real SUMO connection), avoiding U-turns where another way exists, drawn with the env's
  ``np_random``.
* **Driving.** highway-env's :class:`~highway_env.vehicle.behavior.IDMVehicle` (no lane changes:
  lane-level routes already use the right lanes), target speed = min(lane limit, ``max_speed``).
* **Yielding** from SUMO link states, read from the connection the vehicle is about to take
  (highway-env has no signals or signs of its own): ``M``/``O``/``G`` drive on; ``m``, ``=``,
  ``g``, ``o`` yield to every vehicle inside the junction or about to enter it
  (:attr:`TrafficConfig.foe_lookahead`) on a link that the SUMO ``<request response>`` bits say
  has priority; ``s``/``w`` first stop at the line, then yield the same way; ``r``/``y``/``u``
  (traffic light, phase of the default program at simulated time t, cycling from t = 0) stop at
  the line. Every link also waits while a vehicle on a crossing link (``foes`` bits) is inside
  the junction, and (``yield_to_ego``) while the AV is about to enter on a crossing link.
  Waiting longer than :attr:`TrafficConfig.patience` ends the wait (breaks right-before-left
  and all-way-stop deadlocks). The ego counts as a foe like any vehicle.
* **Collisions** are highway-env's (vehicle rectangles), checked only between vehicles closer
  than :data:`~av_clpf.worlds.road.COLLISION_RANGE`; :func:`collision_fault` says who caused
  one (the follower of a rear-end, else the one that had to give way).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from av_clpf.road.network import STOP_SIGN_STATES
from av_clpf.worlds.kinematics import FastKinematics
from av_clpf.worlds.road import SumoRoad
from av_clpf.worlds.road_network import Connection, SumoRoadNetwork
from av_clpf.worlds.timing import WATCH
from av_clpf.worlds.tracking import on_route_lane_update

GO_STATES = frozenset("MOG")
"""Link letters that never yield."""
RED_STATES = frozenset("ryu")
"""Traffic-light letters that stop at the line (red, yellow, red-yellow); stop signs are
:data:`~av_clpf.road.network.STOP_SIGN_STATES`."""


@dataclass(frozen=True)
class TrafficConfig:
    """Background IDM traffic around the ego."""

    density: float = 14.0
    """Target number of vehicles per km of passenger lane inside the bubble [veh/km]."""
    radius: float = 130.0
    """Bubble radius around the ego where vehicles are spawned [m]."""
    despawn_radius: float = 170.0
    """Vehicles farther than this from the ego are removed [m]."""
    min_spawn_distance: float = 25.0
    """No vehicle is spawned closer than this to the ego [m]."""
    spawn_clearance: float = 14.0
    """Minimum distance from a new vehicle to every other vehicle [m]."""
    spawn_per_step: int = 3
    """At most this many vehicles are spawned per decision step [veh]."""
    max_vehicles: int = 30
    """Cap on the number of background vehicles [veh]."""
    route_edges: int = 10
    """Length of a random route [edges]."""
    max_speed: float = 11.0
    """Highest IDM target speed (lane limits above it are not used) [m/s]."""
    yield_distance: float = 30.0
    """A vehicle checks its right of way within this distance of the stop line [m]."""
    foe_lookahead: float = 3.0
    """A foe about to enter the junction within this time at its speed has priority [s]."""
    foe_distance: float = 40.0
    """... if at most this far from the junction [m]."""
    stop_speed: float = 0.5
    """Below this speed a vehicle counts as stopped at a stop sign [m/s]."""
    stop_zone: float = 8.0
    """... if its front is within this distance of the line [m]."""
    line_gap: float = 1.0
    """Where a waiting vehicle's front stops, before the line [m]."""
    yield_to_ego: bool = True
    """Background drivers also give way to the AV on a crossing link when it is about to enter
    (the AV follows its policy, not SUMO's right of way; without this, crashes the MDP cannot
    represent dominate) [-]."""
    patience: float = 8.0
    """Longest wait before driving on anyway (breaks deadlocks) [s]."""

    def __post_init__(self) -> None:
        if min(self.radius, self.despawn_radius, self.max_speed, self.foe_lookahead, self.patience) <= 0:
            raise ValueError("radius, despawn_radius, max_speed, foe_lookahead and patience must be positive")
        if self.density < 0 or self.max_vehicles < 0 or self.spawn_per_step < 0 or self.route_edges < 1:
            raise ValueError("density, max_vehicles, spawn_per_step >= 0 and route_edges >= 1")
        if self.despawn_radius < self.radius:
            raise ValueError("despawn_radius must be at least radius")


def link_letter(network: SumoRoadNetwork, conn: Connection, t: float) -> str:
    """The link's state now: the signal's letter at a traffic light, else SUMO's link state."""
    if conn.tls:
        return network.tls_state(conn.tls, conn.tl_index, t)
    return conn.state


def planned_connection(vehicle) -> Connection | None:
    """The connection a vehicle on an edge lane will take next (from its route, else its lane's
    first connection); None inside a junction."""
    net: SumoRoadNetwork = vehicle.road.network
    lane_index = tuple(vehicle.lane_index) if vehicle.lane_index is not None else None
    if lane_index is None or lane_index in net.connections:
        return None
    for entry in vehicle.route or ():
        if entry[0] == lane_index[1]:
            key = (entry[0], entry[1], entry[2] if entry[2] is not None else 0)
            return net.connections.get(key)
    options = net.connections_from.get(lane_index)
    return options[0] if options else None


def junction_occupancy(
    road: SumoRoad, config: TrafficConfig
) -> dict[str, list[tuple[object, int, bool, float]]]:
    """junction id -> [(vehicle, link index, inside, time to arrival [s])], cached per sim step.

    Inside: on one of the junction's connection lanes. Approaching: on an edge lane ending at
    the junction, within ``foe_distance``; its link is the planned connection.
    """
    cache = getattr(road, "_occupancy", None)
    if cache is not None and cache[0] == road.time:
        return cache[1]
    net = road.network
    out: dict[str, list] = {}
    for v in road.vehicles:
        if v.lane_index is None:
            continue
        key = tuple(v.lane_index)
        conn = net.connections.get(key)
        if conn is not None:
            out.setdefault(conn.junction, []).append((v, conn.link_index, True, 0.0))
            continue
        dist = road.to_lane_end(v)
        if dist > config.foe_distance:
            continue
        conn = planned_connection(v)
        if conn is None:
            continue
        tta = max(dist, 0.0) / v.speed if v.speed > 1e-3 else np.inf
        out.setdefault(conn.junction, []).append((v, conn.link_index, False, float(tta)))
    road._occupancy = (road.time, out)
    return out


def _bit(bits: str, j: int) -> bool:
    """Bit j of a SUMO request bit string (link 0 is the last character)."""
    return 0 <= j < len(bits) and bits[len(bits) - 1 - j] == "1"


def has_priority_foe(road: SumoRoad, vehicle, conn: Connection, config: TrafficConfig) -> bool:
    """A vehicle on a crossing link is inside the junction (SUMO ``foes`` bits: never drive into
    it), or one with right of way over ``conn`` (``response`` bits) is about to enter it."""
    net = road.network
    response = net.prohibits.get(conn.junction, {}).get(conn.link_index, "")
    foes = net.foes.get(conn.junction, {}).get(conn.link_index, "")
    if "1" not in response and "1" not in foes:
        return False
    for other, link, inside, tta in junction_occupancy(road, config).get(conn.junction, ()):
        if other is vehicle or link < 0:
            continue
        if inside and _bit(foes, link):
            return True
        if (
            config.yield_to_ego
            and getattr(other, "is_ego", False)
            and _bit(foes, link)
            and tta <= config.foe_lookahead
        ):
            return True
        if _bit(response, link) and (inside or tta <= config.foe_lookahead):
            return True
    return False


class TrafficVehicle(FastKinematics, IDMVehicle):
    """An IDM vehicle on a lane-level SUMO route that yields by SUMO's link states."""

    config: TrafficConfig = TrafficConfig()

    def __init__(
        self,
        road,
        position,
        heading=0.0,
        speed=0.0,
        target_lane_index=None,
        target_speed=None,
        route=None,
        config: TrafficConfig | None = None,
    ) -> None:
        self.config = config or TrafficConfig()
        self.lane_index = target_lane_index
        super().__init__(
            road,
            position,
            heading,
            speed,
            target_lane_index,
            target_speed,
            route,
            enable_lane_change=False,
            timer=0.0,
        )
        self.stopped_at: str | None = None
        self.wait = 0.0

    def on_state_update(self) -> None:
        on_route_lane_update(self)

    def act(self, action=None) -> None:
        """IDM along the route (upstream's equations in scalar math), capped by yielding."""
        if self.crashed:
            return
        timed = WATCH.on  # timed per vehicle only when profiling: this runs for every car and substep
        t = time.perf_counter() if timed else 0.0
        steering = self.follow_and_steer()
        front, gap = self.road.leader(self)
        acc = self.idm(front, gap)
        if timed:
            t = WATCH.add("traffic_driving", t)
        stop = self._yield_acceleration()
        if stop is not None:
            acc = min(acc, stop)
        self.action = {"steering": steering, "acceleration": max(-self.ACC_MAX, min(self.ACC_MAX, acc))}
        if timed:
            WATCH.add("traffic_yielding", t)

    def idm(self, front, gap: float | None) -> float:
        """IDM acceleration toward the target speed and behind ``front`` at distance ``gap`` [m/s^2]."""
        a_max = self.COMFORT_ACC_MAX
        v0 = self.target_speed
        limit = self.lane.speed_limit
        if limit < v0:  # max(min(target, limit), 1e-2)
            v0 = limit
        if 1e-2 > v0:
            v0 = 1e-2
        v = self.speed
        if 0.0 > v:
            v = 0.0
        acc = a_max * (1.0 - (v / v0) ** self.DELTA)
        if front is not None:
            dv = v - front.speed * math.cos(front.heading - self.heading)
            ab = math.sqrt(-a_max * self.COMFORT_ACC_MIN)
            d_star = self.DISTANCE_WANTED + v * self.TIME_WANTED + v * dv / (2 * ab)
            acc -= a_max * (d_star / (1e-2 if 1e-2 > gap else gap)) ** 2
        return acc

    def step(self, dt: float) -> None:
        super().step(dt)
        self.wait = self.wait + dt if self.speed < self.config.stop_speed else 0.0

    def _yield_acceleration(self) -> float | None:
        """IDM acceleration toward a stopped obstacle at the stop line, if the vehicle must wait."""
        cfg = self.config
        road = self.road
        net: SumoRoadNetwork = road.network
        if self.lane_index in net.connections:
            return None
        dist = road.to_lane_end(self)
        if dist > cfg.yield_distance:
            return None
        conn = planned_connection(self)
        if conn is None:
            return None
        letter = link_letter(net, conn, self.road.time)
        must_wait = False
        if letter in GO_STATES:
            must_wait = has_priority_foe(self.road, self, conn, cfg)
            if not must_wait:
                return None
        if letter in RED_STATES:
            # stop unless it is too late to stop comfortably
            must_wait = dist > self.speed**2 / (2 * -self.COMFORT_ACC_MIN)
        else:
            if letter in STOP_SIGN_STATES and self.stopped_at != conn.junction:
                if self.speed < cfg.stop_speed and dist < cfg.stop_zone:
                    self.stopped_at = conn.junction
                else:
                    must_wait = True
            if not must_wait:
                must_wait = has_priority_foe(self.road, self, conn, cfg)
        if must_wait and self.wait > cfg.patience and letter not in RED_STATES:
            must_wait = False
        if not must_wait:
            return None
        gap = max(dist - cfg.line_gap, 0.05)
        ab = np.sqrt(-self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN)
        d_star = cfg.line_gap + self.speed * self.TIME_WANTED + self.speed**2 / (2 * ab)
        return float(self.COMFORT_ACC_MAX * (1.0 - (d_star / gap) ** 2))


def random_route(network: SumoRoadNetwork, lane_index, edges: int, rng: np.random.Generator) -> list:
    """A lane-level route from an edge lane: ``edges`` SUMO edges via random connections (no
    U-turn where another connection exists). Entries are highway-env lane indices."""
    route = [tuple(lane_index)]
    current = tuple(lane_index)
    for _ in range(edges):
        options = network.connections_from.get(current, [])
        if not options:
            break
        straight_on = [c for c in options if c.direction != "t"] or options
        conn = straight_on[int(rng.integers(len(straight_on)))]
        route += [conn.lane, conn.to_lane]
        current = conn.to_lane
    return route


def vehicle_link(vehicle) -> Connection | None:
    """The connection a vehicle is on (inside a junction) or about to take."""
    net: SumoRoadNetwork = vehicle.road.network
    if vehicle.lane_index is None:
        return None
    conn = net.connections.get(tuple(vehicle.lane_index))
    return conn if conn is not None else planned_connection(vehicle)


STANDING_SPEED = 0.5
"""A vehicle slower than this is standing and never causes a collision [m/s]."""
REAR_END_ANGLE = math.pi / 4
"""Headings within this of each other make a collision a rear-end one [rad]."""


def collision_fault(vehicle, other, network: SumoRoadNetwork) -> bool:
    """Whether ``vehicle`` caused its collision with ``other``.

    * A standing vehicle (below :data:`STANDING_SPEED`) never does.
    * A vehicle out of its lane (a corner over the lane edge by more than
      :data:`LANE_TOLERANCE`) does, if the other is in its own.
    * Rear-end (headings within :data:`REAR_END_ANGLE`): the follower, i.e. the vehicle behind
      the other along its own heading.
    * Crossing paths at one junction (both inside it or at its stop line): the one that had to
      give way -- its link yields to the other's (SUMO ``<request response>`` bits) and not the
      other way round -- else the one that entered the junction later.
    * Otherwise (head-on or sideswipe on the road): the one reaching further over its lane edge.

    Heading, lane and route are the vehicles' at the collision.
    """
    if vehicle.speed < STANDING_SPEED:
        return False
    mine_over, theirs_over = _over_edge(vehicle), _over_edge(other)
    if (mine_over > LANE_TOLERANCE) != (theirs_over > LANE_TOLERANCE):
        return mine_over > LANE_TOLERANCE
    heading = np.array([math.cos(vehicle.heading), math.sin(vehicle.heading)])
    d_heading = abs((vehicle.heading - other.heading + math.pi) % (2 * math.pi) - math.pi)
    if d_heading < REAR_END_ANGLE:
        return float(np.dot(other.position - vehicle.position, heading)) > 0
    if other.speed < STANDING_SPEED:
        return True
    mine, theirs = vehicle_link(vehicle), vehicle_link(other)
    at = [_at_junction(v, network) for v in (vehicle, other)]
    if mine is not None and theirs is not None and mine.junction == theirs.junction and all(at):
        table = network.prohibits.get(mine.junction, {})
        i_yield = _bit(table.get(mine.link_index, ""), theirs.link_index)
        they_yield = _bit(table.get(theirs.link_index, ""), mine.link_index)
        if i_yield != they_yield:
            return i_yield
        return _entered(vehicle, mine) > _entered(other, theirs)
    return mine_over > theirs_over


LANE_TOLERANCE = 0.5
"""A vehicle whose side is more than this beyond its lane's edge is out of its lane [m]."""


def _over_edge(vehicle) -> float:
    """How far the vehicle's body (its farthest corner, at its angle to the lane) reaches over
    its lane's edge [m] (negative: inside it)."""
    lane = getattr(vehicle, "lane", None)
    if lane is None:
        return -math.inf
    lon, lateral = lane.local_coordinates(vehicle.position)
    angle = vehicle.heading - lane.heading_at(lon)
    half = 0.5 * (vehicle.LENGTH * abs(math.sin(angle)) + vehicle.WIDTH * abs(math.cos(angle)))
    return abs(lateral) + half - lane.width_at(0.0) / 2


JUNCTION_REACH = 2.0
"""A vehicle whose front is within this of its stop line is at the junction [m]."""


def _at_junction(vehicle, network: SumoRoadNetwork) -> bool:
    """Inside a junction, or at its stop line (front within :data:`JUNCTION_REACH`)."""
    if tuple(vehicle.lane_index) in network.connections:
        return True
    return vehicle.road.to_lane_end(vehicle) <= JUNCTION_REACH


def _entered(vehicle, conn: Connection | None) -> float:
    """When the vehicle entered the junction of ``conn`` [s] (inf if it has not)."""
    where = getattr(vehicle, "entered_junction", None)
    if conn is None or where is None or where[0] != conn.junction:
        return math.inf
    return where[1]


def _distances(vehicles: list, point: np.ndarray) -> np.ndarray:
    """Distance of each vehicle's position from ``point``, [n] [m] (numpy's hypot, as before)."""
    if not vehicles:
        return np.zeros(0)
    d = np.array([v.position for v in vehicles]) - point
    return np.hypot(d[:, 0], d[:, 1])


class TrafficManager:
    """Spawns and removes :class:`TrafficVehicle` s in the bubble around the ego, on every lane
    (the ego's own lanes too: the ego follows a leader like any car)."""

    def __init__(self, road: SumoRoad, config: TrafficConfig, rng: np.random.Generator) -> None:
        self.road = road
        self.config = config
        self.rng = rng
        self.spawned = 0

    def vehicles(self) -> list[TrafficVehicle]:
        return [v for v in self.road.vehicles if isinstance(v, TrafficVehicle)]

    def update(self, ego: Vehicle) -> None:
        """Remove vehicles that left (bubble, route, crash), then spawn up to the target density."""
        cfg = self.config
        net = self.road.network
        keep = []
        vehicles = self.road.vehicles
        far = _distances(vehicles, ego.position) > cfg.despawn_radius
        for v, v_far in zip(vehicles, far.tolist(), strict=True):
            if isinstance(v, TrafficVehicle):
                key = tuple(v.lane_index)
                lane = net.get_lane(key)
                s_v = self.road.coordinates(v, key)[0]
                done = not net.next_lanes.get(key) and s_v > lane.length - v.LENGTH
                if v_far or done or not v.route or v.crashed:
                    continue
            keep.append(v)
        self.road.vehicles = keep
        self.road._by_lane = None
        self.spawn(ego)

    def spawn(self, ego: Vehicle) -> None:
        """Spawn up to the target density on the edge lanes in the bubble."""
        cfg = self.config
        net = self.road.network
        lo, hi = ego.position - cfg.radius, ego.position + cfg.radius
        lanes, lengths = net.edge_lanes_in_box(lo, hi)
        if not lanes:
            return
        # about pi r^2 / (2r)^2 of the box's lane length is inside the circle
        target = min(cfg.max_vehicles, int(round(cfg.density * lengths.sum() / 1000.0 * np.pi / 4)))
        count = len(self.vehicles())
        weights = lengths / lengths.sum()
        for _ in range(min(cfg.spawn_per_step, max(target - count, 0))):
            k = lanes[int(self.rng.choice(len(lanes), p=weights))]
            lane = net.get_lane(k)
            s = float(self.rng.uniform(0.0, max(lane.length - 1.0, 0.0)))
            pos = lane.position(s, 0.0)
            d_ego = np.hypot(*(pos - ego.position))
            if d_ego < cfg.min_spawn_distance or d_ego > cfg.radius:
                continue
            if (_distances(self.road.vehicles, pos) < cfg.spawn_clearance).any():
                continue
            speed = min(lane.speed_limit, cfg.max_speed)
            v = TrafficVehicle(
                self.road,
                pos,
                lane.heading_at(s),
                float(self.rng.uniform(0.5, 1.0)) * speed,
                target_lane_index=k,
                target_speed=speed,
                route=random_route(net, k, cfg.route_edges, self.rng),
                config=cfg,
            )
            self.road.vehicles.append(v)
            self.spawned += 1
        self.road._by_lane = None


__all__ = [
    "STANDING_SPEED",
    "TrafficConfig",
    "TrafficManager",
    "TrafficVehicle",
    "collision_fault",
    "has_priority_foe",
    "junction_occupancy",
    "link_letter",
    "planned_connection",
    "random_route",
    "vehicle_link",
]
