"""``av_clpf/SumoIntersection-v0``: the AV MDP of Section VI-A-2 replayed in highway-env on SUMO geometry.

The tabular MDP (:mod:`av_clpf.road.mdp`) abstracts a drive through a SUMO network; this env
puts the same decisions into a continuous world: the network lifted to highway-env
(:mod:`av_clpf.road.highway`), IDM background traffic that yields by SUMO's link states
(:mod:`av_clpf.road.traffic`), and the discrete state read off the world with
:class:`~av_clpf.road.grounding.Grounding`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.vehicle.controller import ControlledVehicle

from av_clpf.core.domain import Environment
from av_clpf.road.mdp import NUM_ACTIONS, canonical_direction
from av_clpf.worlds.grounding import Grounding, GroundingConfig
from av_clpf.worlds.highway import (
    FastKinematics,
    HighwayConfig,
    SumoRoad,
    SumoRoadNetwork,
    network_for_file,
    on_route_lane_update,
)
from av_clpf.worlds.traffic import TrafficConfig, TrafficManager, junction_occupancy

EGO_COLOR = (50, 200, 0)
"""highway-env's ego green [RGB]."""


@dataclass(frozen=True)
class SumoIntersectionConfig:
    """Every setting of :class:`SumoIntersectionEnv`; ``config=`` overrides fields by name
    (flat keys of any of the three parts, or ``{"highway": {...}, "traffic": {...}, ...}``)."""

    highway: HighwayConfig = field(default_factory=HighwayConfig)
    """Network lifting, simulation frequency and screen."""
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    """Background traffic."""
    grounding: GroundingConfig = field(default_factory=GroundingConfig)
    """Continuous -> discrete thresholds (constraints, obstruction)."""
    line_offset: float = 0.2
    """The ego waits with its front this far before the stop line (at reset, and when the policy
    stops in the stop-line bin) [m]."""
    lane_change_distance: float = 60.0
    """Within this distance of the junction the ego moves to the lane its movement leaves from [m]."""
    stop_decel: float = 6.0
    """Largest deceleration the ego uses to stop at the line when the policy waits in the
    stop-line bin; below ``GroundingConfig.hard_brake_decel`` so that a soft stop is never a hard
    brake (beyond it the ego stops a little past the line, still counted as at the line) [m/s^2]."""
    min_ramp_rate: float = 0.5
    """Smallest acceleration the ego uses to hold its target speed [m/s^2]."""

    @staticmethod
    def from_overrides(overrides: dict[str, Any] | None) -> SumoIntersectionConfig:
        """A config from a dict of overrides; unknown keys raise ValueError."""
        cfg = SumoIntersectionConfig()
        if not overrides:
            return cfg
        parts = {"highway": cfg.highway, "traffic": cfg.traffic, "grounding": cfg.grounding}
        top: dict[str, Any] = {}
        sub: dict[str, dict[str, Any]] = {k: {} for k in parts}
        own = {f.name for f in fields(cfg)} - set(parts)
        for key, value in overrides.items():
            if key in parts and isinstance(value, dict):
                sub[key].update(value)
                continue
            if key in parts and isinstance(value, type(parts[key])):
                parts[key] = value
                continue
            owners = [name for name, part in parts.items() if key in {f.name for f in fields(part)}]
            if key in own:
                top[key] = value
            elif owners:
                sub[owners[0]][key] = value
            else:
                raise ValueError(f"unknown SumoIntersection config key {key!r}")
        for name, values in sub.items():
            known = {f.name for f in fields(parts[name])}
            bad = set(values) - known
            if bad:
                raise ValueError(f"unknown {name} config key(s): {', '.join(sorted(bad))}")
            top[name] = replace(parts[name], **values)
        return replace(cfg, **top)


class EgoVehicle(FastKinematics, ControlledVehicle):
    """The AV: steers along its lane-level route (highway-env's lateral controller) and ramps its
    speed linearly to the target speed within one decision period, which is the MDP's motion
    model (it integrates the mean of the old and new speed level); highway-env's own first-order
    speed control (``TAU_ACC = 0.6 s``) would brake harder at the start of a period and make
    every soft brake a hard one."""

    color = EGO_COLOR
    is_ego = True

    def __init__(self, road, position, heading=0.0, speed=0.0, target_lane_index=None, route=None) -> None:
        self.lane_index = target_lane_index
        super().__init__(road, position, heading, speed, target_lane_index, speed, route)
        self.ramp_rate = 0.0
        self.MAX_SPEED = 40.0

    def on_state_update(self) -> None:
        on_route_lane_update(self)

    def act(self, action=None) -> None:
        self.follow_road()
        dt = 1.0 / self.road_frequency
        error = self.target_speed - self.speed
        acc = max(-self.ramp_rate, min(self.ramp_rate, error / dt))
        steering = self.steering_control(self.target_lane_index)
        self.action = {"steering": steering, "acceleration": acc}

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0:  # a ramp never reverses
            self.speed = 0.0


class SumoIntersectionEnv(gym.Env):
    """AV navigation on a SUMO network in highway-env (paper Section VI-A-2).

    ## Description
    The ego drives from a start intersection to a goal intersection of a SUMO network (any
    network the AV domain accepts: a bundled scenario name, a scenario ``.toml`` or a
    ``.net.xml[.gz]``), among IDM traffic that yields by SUMO's link states. Each step is one
    decision period (1 s, highway-env's policy period) of ``simulation_frequency`` substeps.
    The observation is the discrete MDP state ``(goal, approach, o, pr, s, x)`` read off the
    world: x is the distance of the ego's front to the stop line in position bins, s the nearest
    speed level (highway-env's target speeds), o whether a vehicle is inside the junction
    ahead on a link that crosses one of the ego's movements (SUMO ``foes`` bits), or about to
    enter it (only inside the near zone), pr whether
    the ego's movement is protected (SUMO link state ``M``/``O``; at a traffic light, green
    ``G`` of the default program at the time the approach is entered).

    ## Actions
    ``Discrete(16)``, a = d * 4 + m as in the MDP: d (left, straight, right, U-turn) is the
    movement taken when the ego crosses from the stop-line bin (the first crossing decision
    fixes it; a direction the junction lacks is replaced by the canonical one), m (accelerate,
    nothing, soft brake, hard brake) sets the target speed one level up, same, one down, two
    down; the ego ramps to it within the period. ``info["action_mask"]`` is the MDP's mask.

    ## Rewards
    ``-decision_period`` per step (travel time, the MDP's nominal reward).

    ## Termination
    Terminated when the ego reaches the goal's stop line (the MDP's goal states) or collides;
    truncated after the MDP's ``max_steps``. ``info`` holds ``state``, ``c1``/``c2`` (the
    continuous constraint violations of the step, :meth:`Grounding.violations`), ``collision``,
    ``action_mask``, ``approach``, ``distance`` [m], ``speed`` [m/s], ``obstructed``.

    Args:
        network: Bundled AV scenario name, scenario TOML, SUMO network file, or an already
            loaded AV :class:`~av_clpf.core.domain.Environment`.
        render_mode: None or ``"rgb_array"`` (H x W x 3 uint8 frames centred on the ego).
        config: Overrides of :class:`SumoIntersectionConfig` (flat field names or sub-dicts).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self,
        network: str | os.PathLike[str] | Environment = "train",
        render_mode: str | None = None,
        config: dict[str, Any] | SumoIntersectionConfig | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.cfg = (
            config
            if isinstance(config, SumoIntersectionConfig)
            else SumoIntersectionConfig.from_overrides(config)
        )
        if isinstance(network, Environment):
            self.environment = network
        else:
            from av_clpf.road import load_environment

            self.environment = load_environment(network)
        self.grounding = Grounding(self.environment, self.cfg.grounding)
        self.network: SumoRoadNetwork = network_for_file(self.grounding._network_file, self.cfg.highway)
        self.graph = self.grounding.graph
        check_drawable(self.network, self.graph)
        self.layout = self.grounding.layout
        self.mdp = self.environment.mdp
        self.max_steps = int(self.environment.max_steps)
        self.period = float(self.grounding.av.decision_period)
        self.substeps = max(1, int(round(self.cfg.highway.simulation_frequency * self.period)))
        self.dt = self.period / self.substeps
        self.observation_space = spaces.Discrete(self.layout.num_states)
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self._canonical = canonical_direction(self.graph.movements)
        self._junction_ids = self.graph.junction_ids
        self.frame_hook: Callable[[SumoIntersectionEnv], None] | None = None
        """Called every ``frame_every`` substeps within a step (rendered rollouts draw intermediate
        frames with it)."""
        self.frame_every = self.substeps
        self.road: SumoRoad | None = None
        self.ego: EgoVehicle | None = None
        self._renderer = None
        self._foes_cache: dict[int, frozenset] = {}

    # -- world helpers -------------------------------------------------------------------------
    def _connection(self, lane, to_edge: str):
        """A connection from ``lane`` (else from any lane of its edge) into ``to_edge``."""
        net = self.network
        own = [c for c in net.connections_from.get(tuple(lane), []) if c.to_lane[0] == f">{to_edge}"]
        if own:
            return own[0]
        edge = lane[0][1:]
        cands = [
            c
            for ln in net.edge_lanes[edge]
            for c in net.connections_from.get(ln, [])
            if c.to_lane[0] == f">{to_edge}"
        ]
        cands.sort(key=lambda c: abs(c.from_lane[2] - lane[2]))
        return cands[0]

    def _route_into(self, from_lane, approach: int) -> list:
        """Route entries from the end of ``from_lane`` through the connection into an approach and
        along its chain."""
        chain = self.graph.approach_edges[approach]
        conn = self._connection(from_lane, chain[0])
        return [conn.lane, *self._chain_lanes_from(conn.to_lane, chain)]

    def _set_route(self, approach: int, next_approach: int) -> None:
        """Ego route: the rest of its current chain, then the movement into ``next_approach``."""
        ego = self.ego
        net = self.network
        lane = tuple(ego.lane_index)
        chain = self.graph.approach_edges[approach]
        edge = lane[0][1:] if lane not in net.connections else None
        if edge is None or edge not in chain:  # inside a junction of the chain: keep going
            return
        rest = self._chain_lanes_from(lane, chain[chain.index(edge) :])
        tail = self._route_into(rest[-1], next_approach)
        ego.route = rest + tail
        ego.target_lane_index = lane

    def _chain_lanes_from(self, lane, edges) -> list:
        """Lane-level route from an edge lane of ``edges[0]`` along the SUMO edges ``edges``."""
        route = [tuple(lane)]
        current = tuple(lane)
        for nxt in edges[1:]:
            conn = self._connection(current, nxt)
            route += [conn.lane, conn.to_lane]
            current = conn.to_lane
        return route

    def _reserved(self) -> frozenset:
        """SUMO edges of the ego's route ahead (kept free of traffic: the MDP has no car following)."""
        net = self.network
        edges = {e[0][1:] for e in self.ego.route or () if tuple(e) not in net.connections}
        key = tuple(self.ego.lane_index)
        if key not in net.connections:
            edges.add(key[0][1:])
        return frozenset(edges)

    def _front_distance(self) -> tuple[int, float] | None:
        """(approach, distance along it [m]) of the ego's front bumper."""
        ego = self.ego
        net = self.network
        key = tuple(ego.lane_index)
        lane = net.get_lane(key)
        lon = lane.local_coordinates(ego.position)[0]
        front = lon + ego.LENGTH / 2
        if key not in net.connections and front > lane.length and self._committed is None:
            front = lane.length  # waiting with the front a little past the line: still at it
        elif key not in net.connections and front > lane.length:
            # the front is past the stop line of a crossing: it is in the junction
            nxt = next((tuple(e) for e in ego.route or () if e[0] == key[1] and e[2] is not None), None)
            nxt = nxt or next(iter(net.next_lanes.get(key, [])), None)
            if nxt is not None:
                key, front = nxt, front - lane.length
            else:
                front = lane.length
        edge, pos = net.sumo_position(key, front)
        return self.grounding.locate(edge, pos)

    def _foe_links(self, approach: int) -> frozenset:
        """Links of the junction ahead that cross one of the approach's movements (SUMO
        ``foes`` bits, the same table the MDP's P(o) is grounded in), cached."""
        found = self._foes_cache.get(approach)
        if found is None:
            net = self.network
            last = self.graph.approach_edges[approach][-1]
            junction = self._junction_ids[int(self.graph.to_junction[approach])]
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

    def _obstructed(self, approach: int) -> bool:
        """A vehicle on a link crossing the ego's movements is inside the junction ahead, or about
        to enter it within ``obstruction_lookahead`` s and ``obstruction_distance`` m."""
        cfg = self.cfg.grounding
        foes = self._foe_links(approach)
        if not foes:
            return False
        junction = self._junction_ids[int(self.graph.to_junction[approach])]
        net = self.network
        for other, link, inside, tta in junction_occupancy(self.road, self.cfg.traffic).get(junction, ()):
            if other is self.ego or link not in foes:
                continue
            if inside:
                return True
            key = tuple(other.lane_index)
            lane = net.get_lane(key)
            dist = lane.length - lane.local_coordinates(other.position)[0] - other.LENGTH / 2
            if dist <= cfg.obstruction_distance and tta <= cfg.obstruction_lookahead:
                return True
        return False

    def _protected(self, approach: int) -> bool:
        """pr of an approach when entered: SUMO link state M/O of its canonical movement; at a
        traffic light, that link shows G now (default program)."""
        d = int(self._canonical[approach])
        target = int(self.graph.movements[approach, d])
        if target < 0:
            return False
        last = self.graph.approach_edges[approach][-1]
        first = self.graph.approach_edges[target][0]
        road = self.network.connection_road(last, first)
        if road is None:
            return bool(self.graph.protection[approach] >= 0.5)
        conns = [
            self.network.connections[(*road, i)] for i in range(len(self.network.graph[road[0]][road[1]]))
        ]
        conn = conns[0]
        if conn.tls:
            return self.network.tls_state(conn.tls, conn.tl_index, self.road.time) == "G"
        return conn.state in "MO"

    def _read_state(self) -> int:
        hit = self._front_distance()
        if hit is None:
            hit = (self._approach, self._distance)
        approach, distance = hit
        if approach != self._approach:
            self._pr = self._protected(approach)
            self._committed = None
        self._approach, self._distance = int(approach), float(distance)
        near = self.grounding.in_near_zone(approach, distance)
        self._obs_flag = bool(near and self._obstructed(approach))
        return self.grounding.state(self._goal, approach, self._obs_flag, self._pr, self.ego.speed, distance)

    # -- gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        rng = self.np_random
        self.road = SumoRoad(self.network, np_random=rng)
        goal, approach = self.grounding.sample_trip(rng)
        self._goal = goal
        net = self.network
        last_edge = self.graph.approach_edges[approach][-1]
        d = int(self._canonical[approach])
        target = int(self.graph.movements[approach, d])
        lanes = net.edge_lanes[last_edge]
        conn_lanes = [
            c.from_lane
            for c in net.connections.values()
            if c.from_lane in lanes and c.to_lane[0] == f">{self.graph.approach_edges[target][0]}"
        ]
        start_lane = conn_lanes[0] if conn_lanes else lanes[0]
        lane = net.get_lane(start_lane)
        s = max(lane.length - EgoVehicle.LENGTH / 2 - self.cfg.line_offset, 0.0)
        ego = EgoVehicle(
            self.road, lane.position(s, 0.0), lane.heading_at(s), 0.0, target_lane_index=start_lane
        )
        ego.road_frequency = 1.0 / self.dt
        self.ego = ego
        self.road.vehicles.append(ego)
        self._approach, self._distance = approach, float(self.graph.length[approach])
        self._pr = self._protected(approach)
        self._committed = None
        self._set_route(approach, target)
        self.traffic = TrafficManager(self.road, self.cfg.traffic, rng)
        reserved = self._reserved()
        for _ in range(int(np.ceil(self.cfg.traffic.max_vehicles / max(self.cfg.traffic.spawn_per_step, 1)))):
            self.traffic.spawn(ego, reserved)
        self.steps = 0
        self.state = self._read_state()
        return self.state, self._info(self.state, False, False, False, 0.0)

    def _info(self, state: int, c1: bool, c2: bool, collision: bool, max_decel: float) -> dict:
        live = self.grounding.nearest_live_state(state)
        return {
            "state": int(state),
            "c1": bool(c1),
            "c2": bool(c2),
            "collision": bool(collision),
            "action_mask": self.mdp.action_mask[live].copy(),
            "approach": int(self._approach),
            "distance": float(self._distance),
            "speed": float(self.ego.speed),
            "obstructed": bool(self._obs_flag),
            "max_decel": float(max_decel),
            "paper_state": {
                k: int(v[0]) for k, v in self.environment.meta.paper_state(np.array([state])).items()
            },
        }

    def step(self, action: int) -> tuple[int, float, bool, bool, dict]:
        a = int(action)
        state = self.state
        approach, distance, obstructed = self._approach, self._distance, self._obs_flag
        ego = self.ego
        g = self.grounding
        target = g.target_speed(state, a)
        if g.at_stop_line(approach, distance) and target > 0 and self._committed is None:
            nxt = g.next_approach(approach, a)
            if nxt < 0:
                nxt = int(self.graph.movements[approach, int(self._canonical[approach])])
            self._committed = nxt
            self._set_route(approach, nxt)
        elif self._committed is None:
            self._set_route(approach, int(self.graph.movements[approach, int(self._canonical[approach])]))
        self._lane_for_movement(approach)
        ego.target_speed = target
        ego.ramp_rate = max(abs(target - ego.speed) / self.period, self.cfg.min_ramp_rate)
        if target == 0.0 and g.at_stop_line(approach, distance):
            # waiting happens at the line: brake harder if the ramp would overshoot it
            to_line = g.distance_to_stop_line(approach, distance) - self.cfg.line_offset
            if ego.speed > 0:
                needed = ego.speed**2 / (2 * max(to_line, 1e-2))
                ego.ramp_rate = max(ego.ramp_rate, min(needed, self.cfg.stop_decel))
        max_decel = 0.0
        for i in range(self.substeps):
            before = ego.speed
            self.road.act()
            self.road.step(self.dt)
            max_decel = max(max_decel, (before - ego.speed) / self.dt)
            if self.frame_hook is not None and (i + 1) % self.frame_every == 0 and i + 1 < self.substeps:
                self.frame_hook(self)
            if ego.crashed:
                break
        self.traffic.update(ego, self._reserved())
        self.steps += 1
        c1, c2 = g.violations(approach, distance, obstructed, ego.speed, max_decel)
        self.state = self._read_state()
        collision = bool(ego.crashed)
        terminated = bool(g.goal_reached(self.state) or collision)
        truncated = bool(not terminated and self.steps >= self.max_steps)
        reward = -self.period
        return self.state, reward, terminated, truncated, self._info(self.state, c1, c2, collision, max_decel)

    def _lane_for_movement(self, approach: int) -> None:
        """Near the junction, move to the lane the route's next connection leaves from."""
        ego = self.ego
        net = self.network
        key = tuple(ego.lane_index)
        if key in net.connections or not ego.route:
            return
        lane = net.get_lane(key)
        if lane.length - lane.local_coordinates(ego.position)[0] > self.cfg.lane_change_distance:
            return
        for entry in ego.route:
            conn = net.connections.get(tuple(entry)) if entry[2] is not None else None
            if conn is not None and conn.from_lane[:2] == key[:2]:
                ego.target_lane_index = conn.from_lane
                return

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from av_clpf.worlds.graphics import SceneRenderer

        if self._renderer is None:
            self._renderer = SceneRenderer(self.network, self.cfg.highway)
        return self._renderer.render(self.road, self.ego)

    def close(self) -> None:
        self._renderer = None


def check_drawable(network: SumoRoadNetwork, graph) -> None:
    """Every approach edge of the AV graph is a highway-env road and every movement and chain
    link a connection road; else :class:`~av_clpf.errors.InputError` naming the first gap."""
    from av_clpf.errors import InputError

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
