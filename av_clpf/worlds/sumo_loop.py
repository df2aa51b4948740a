"""SUMO in closed loop: the AV policy drives an ego car through real background traffic
(paper Section VI-A-2, checked against the simulator instead of the tabular model).

One libsumo simulation runs on the scenario's network. Background traffic comes from SUMO's own
tools -- ``randomTrips.py`` (routed by ``duarouter``) with an explicit seed -- and keeps running
the whole time; the ego episodes follow one another in the same simulation, a fresh one every
:attr:`SumoLoopConfig.episodes_per_simulation` episodes. Each episode:

* draws a trip as the MDP draws its starts (:meth:`Grounding.sample_trip`: a goal, and a start
  approach where the ego waits, stopped, at the stop line);
* every decision period reads the discrete state off SUMO (:class:`Grounding`): the approach and
  position bin from the ego's edge and lane position, the speed level, ``o`` (a foe vehicle
  inside the junction ahead, or about to enter it on a foe link, seen only in the near zone)
  and ``pr`` (the ego's next link is ``M``/``O`` or shows a green ``G`` right now);
* commands the speed the policy's modulation leads to, as a linear ramp over the period (so the
  deceleration of a hard brake is the MDP's, two levels per period), and extends the route turn
  by turn with the policy's direction at each junction;
* measures the two unknown constraints in continuous state (:meth:`Grounding.violations`),
  collisions of the ego, emergency brakes of the vehicles around it and the travel time.

Speed mode: background cars keep SUMO's defaults (31: safe speed, accel and decel bounds,
right of way, red lights). The ego keeps every check but the bound on its deceleration
(:attr:`SumoLoopConfig.ego_speed_mode` = 27): SUMO still caps the commanded speed at the
safe speed (no rear-ending, yield where the link says so, stop at stop signs and red lights),
so the world stays sane, while a commanded brake is followed as sharply as the policy asks.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.core.evaluation import episode_summary
from av_clpf.road.network import _junction_link_indices, sumo_net
from av_clpf.worlds.grounding import Grounding, GroundingConfig

PROTECTED_LINKS = frozenset("MOG")
"""Link states of a protected movement at this moment: major, uncontrolled, green major."""
_EGO_TYPE = "av_clpf_ego"
_BACKGROUND_TYPE = "DEFAULT_VEHTYPE"
_MIN_SPEED = 0.1
"""Speeds below this count as standing when estimating a foe's time to the junction [m/s]."""


@dataclass(frozen=True)
class SumoLoopConfig:
    """The closed-loop SUMO world; every number that is not part of the MDP."""

    step_length: float = 0.1
    """SUMO simulation step [s]; must divide the decision period."""
    insertion_density: float = 100.0
    """Background traffic, randomTrips ``--insertion-density``: departures per hour per km of
    passenger road [veh/h/km]; scales with the network, so every network is similarly busy."""
    traffic_chunk: float = 1800.0
    """Background trips are generated (and routed) in chunks of this much simulated time, each
    with its own seed, as the simulation gets there [s]."""
    warmup: float = 150.0
    """Simulated time before the first ego episode, so the network fills with traffic [s]."""
    insert_timeout: float = 60.0
    """An ego that cannot be inserted at its start (a queue stands there) for this long gives
    up the episode (a failure) [s]."""
    time_to_teleport: float = 300.0
    """SUMO ``--time-to-teleport``: a vehicle stuck this long jumps ahead; an ego that does so
    ends its episode (a failure) [s]."""
    emergency_decel: float = 6.0
    """A vehicle braking harder than this brakes in an emergency: above SUMO's comfortable
    4.5 m/s^2 of a passenger car plus the Krauss model's dawdling [m/s^2]."""
    emergency_radius: float = 50.0
    """Emergency brakes are counted for vehicles within this distance of the ego [m]."""
    ego_speed_mode: int = 27
    """SUMO speed mode of the ego (bits: safe speed 1, max accel 2, max decel 4, right of way
    8, red light 16); 27 drops only the deceleration bound, so a commanded hard brake is as hard
    as the MDP's, and SUMO's safety checks still cap the speed [-]."""
    max_tls_phase: float = 60.0
    """Traffic-light phases are cut to at most this long; a light whose running program leaves a
    link without green (the bundled Braunschweig network comes from a SUMO game that switches
    between one-axis programs holding green for 1000 s) cycles through the phases of all its
    programs instead [s]."""
    episodes_per_simulation: int = 20
    """Ego episodes per SUMO simulation; then a fresh one starts (its own traffic seed, its own
    warm-up), so a gridlock of the background traffic cannot build up over a long evaluation
    [episodes]."""
    plan_depth: int = 2
    """Approaches the ego's SUMO route reaches beyond the current one, each turn predicted with
    the policy's direction at that approach's stop line; the real turn replaces the prediction
    when the ego decides at the line [approaches]."""

    def __post_init__(self) -> None:
        if min(self.step_length, self.insertion_density, self.traffic_chunk) <= 0:
            raise ValueError("step_length, insertion_density and traffic_chunk must be positive")
        if min(self.warmup, self.insert_timeout, self.emergency_radius) < 0 or self.emergency_decel <= 0:
            raise ValueError("warmup, insert_timeout, emergency_radius >= 0 and emergency_decel > 0")
        if self.max_tls_phase <= 0:
            raise ValueError("max_tls_phase must be positive")
        if not 0 <= self.ego_speed_mode < 128 or min(self.plan_depth, self.episodes_per_simulation) < 1:
            raise ValueError(
                "ego_speed_mode: a 7-bit SUMO speed mode; plan_depth, episodes_per_simulation >= 1"
            )


@dataclass(frozen=True)
class _JunctionView:
    """What the ego can see of the intersection at the end of one approach."""

    foe_approach: dict[str, frozenset[str]]
    """Incoming lane of a foe link -> the edges its foe links lead to."""
    foe_internal: tuple[str, ...]
    """Internal lanes of the foe links (inside the junction)."""


def _via_chain(net, via: str) -> list[str]:
    """An internal lane and the internal lanes after it (junctions with internal stops)."""
    out = []
    while via and via not in out:
        out.append(via)
        try:
            nxt = [c.getViaLaneID() or "" for c in net.getLane(via).getOutgoing()]
        except (KeyError, AttributeError):
            break
        via = next((v for v in nxt if v.startswith(":")), "")
    return out


def junction_view(grounding: Grounding, approach: int) -> _JunctionView:
    """Foe links of every movement out of an approach, from the junction's request table."""
    net = sumo_net(grounding._network_file)
    last = net.getEdge(grounding.route_edges(approach)[-1])
    node = last.getToNode()
    index = _junction_link_indices(node)
    conns = {}
    for edge in node.getIncoming():
        for lane in edge.getLanes():
            for c in lane.getOutgoing():
                if id(c) in index:
                    conns[index[id(c)]] = c
    mine = [i for i, c in conns.items() if c.getFrom().getID() == last.getID()]
    foe_approach: dict[str, set[str]] = {}
    internal: list[str] = []
    for j, c in conns.items():
        if j in mine or not any(node.areFoes(i, j) for i in mine):
            continue
        foe_approach.setdefault(c.getFromLane().getID(), set()).add(c.getTo().getID())
        internal.extend(_via_chain(net, c.getViaLaneID() or ""))
    return _JunctionView({k: frozenset(v) for k, v in foe_approach.items()}, tuple(dict.fromkeys(internal)))


def _cycle_traffic_lights(max_phase: float) -> None:
    """Make every traffic light of the running simulation cycle (see ``max_tls_phase``)."""
    import libsumo

    tl = libsumo.trafficlight
    for tls in tl.getIDList():
        logics = {lg.programID: lg for lg in tl.getAllProgramLogics(tls)}
        running = logics.get(tl.getProgram(tls))
        if running is None or not running.getPhases():
            continue
        phases = list(running.getPhases())
        links = len(phases[0].state)
        if not all(any(p.state[i] in "Gg" for p in phases) for i in range(links)):
            phases = [p for _, lg in sorted(logics.items()) for p in lg.getPhases()]
        if all(p.duration <= max_phase for p in phases) and len(phases) == len(running.getPhases()):
            continue
        capped = [
            tl.Phase(min(p.duration, max_phase), p.state, min(p.minDur, max_phase), min(p.maxDur, max_phase))
            for p in phases
        ]
        tl.setProgramLogic(tls, tl.Logic(running.programID, running.type, 0, capped))


def _seed(seed: int, *tags: int) -> int:
    """A derived 31-bit seed for a SUMO tool (randomTrips, sumo itself)."""
    return int(np.random.SeedSequence([int(seed), *tags]).generate_state(1)[0] % (2**31 - 1))


class _Traffic:
    """Background trips from randomTrips.py + duarouter, generated chunk by chunk into a temp dir."""

    def __init__(self, network_file: str, seed: int, config: SumoLoopConfig, folder: Path) -> None:
        self.network_file = network_file
        self.seed = seed
        self.config = config
        self.folder = folder
        self.next_chunk = 0

    def _generate(self, chunk: int) -> Path:
        import sumo

        cfg = self.config
        begin, end = chunk * cfg.traffic_chunk, (chunk + 1) * cfg.traffic_chunk
        trips = self.folder / f"bg{chunk}.trips.xml"
        routes = self.folder / f"bg{chunk}.rou.xml"
        cmd = [
            sys.executable,
            os.path.join(sumo.SUMO_HOME, "tools", "randomTrips.py"),
            "-n", self.network_file,
            "--seed", str(_seed(self.seed, 7, chunk)),
            "-b", f"{begin:g}", "-e", f"{end:g}",
            "--insertion-density", f"{cfg.insertion_density:g}",
            "--vehicle-class", "passenger",
            "--validate",
            "--prefix", f"bg{chunk}_",
            "-o", str(trips), "-r", str(routes),
        ]  # fmt: skip
        env = dict(os.environ, SUMO_HOME=sumo.SUMO_HOME)
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=self.folder)
        if done.returncode != 0 or not routes.is_file():
            tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
            raise RuntimeError(f"randomTrips.py failed on {self.network_file}: {tail[0]}")
        return routes

    def feed(self, now: float, lead: float) -> None:
        """Add every chunk that starts before ``now + lead`` to the running simulation."""
        import libsumo
        import sumolib

        while self.next_chunk * self.config.traffic_chunk <= now + lead:
            routes = self._generate(self.next_chunk)
            for veh in sumolib.output.parse(str(routes), "vehicle"):
                rid = f"r_{veh.id}"
                libsumo.route.add(rid, veh.route[0].edges.split())
                libsumo.vehicle.add(veh.id, rid, typeID=_BACKGROUND_TYPE, depart=veh.depart)
            self.next_chunk += 1


@dataclass
class _Episode:
    """Tallies of one ego episode."""

    c1: int = 0
    c2: int = 0
    violations: int = 0
    steps: int = 0
    success: bool = False
    collision: bool = False
    teleport: bool = False
    emergency_brakes: int = 0
    travel_time: float = float("nan")
    near_steps: int = 0
    obstructed_steps: int = 0
    unstarted: bool = False
    model_violations: int = 0


class _ClosedLoop:
    """One libsumo simulation with the ego episodes run one after another."""

    def __init__(
        self,
        env: Environment,
        policy: np.ndarray,
        grounding: Grounding,
        config: SumoLoopConfig,
        seed: int,
        folder: Path,
    ) -> None:
        self.env = env
        self.policy = np.asarray(policy)
        self.g = grounding
        self.cfg = config
        self.seed = seed
        av = grounding.av
        self.dt = float(av.decision_period)
        self.substeps = int(round(self.dt / config.step_length))
        if self.substeps < 1 or abs(self.substeps * config.step_length - self.dt) > 1e-9:
            raise ValueError("step_length must divide the decision period")
        self.network_file = grounding._network_file
        self.traffic = _Traffic(self.network_file, seed, config, folder)
        self.views: dict[int, _JunctionView] = {}
        self.graph = grounding.graph
        self.junction_of_goal = [int(grounding.road.goals[k]) for k in range(grounding.layout.num_goals)]

    # -- the simulation ---------------------------------------------------------------------------
    def start(self) -> None:
        import libsumo

        if libsumo.simulation.isLoaded():
            raise RuntimeError("a libsumo simulation is already running in this process")
        cfg = self.cfg
        libsumo.start(
            [
                "sumo",
                "-n", self.network_file,
                "--step-length", f"{cfg.step_length:g}",
                "--seed", str(_seed(self.seed, 3)),
                "--collision.check-junctions", "true",
                "--collision.action", "remove",
                "--time-to-teleport", f"{cfg.time_to_teleport:g}",
                "--no-step-log", "true",
                "--no-warnings", "true",
                "--duration-log.disable", "true",
            ]
        )  # fmt: skip
        _cycle_traffic_lights(cfg.max_tls_phase)
        av = self.g.av
        levels = np.asarray(av.speed_levels)
        step = float(np.max(np.diff(levels)))
        vt = libsumo.vehicletype
        vt.copy(_BACKGROUND_TYPE, _EGO_TYPE)
        vt.setAccel(_EGO_TYPE, step / self.dt)
        vt.setDecel(_EGO_TYPE, step / self.dt)
        vt.setEmergencyDecel(_EGO_TYPE, av.hard_brake_levels * step / self.dt)
        vt.setImperfection(_EGO_TYPE, 0.0)
        vt.setSpeedFactor(_EGO_TYPE, av.speed_limit_tolerance)
        vt.setSpeedDeviation(_EGO_TYPE, 0.0)
        vt.setMaxSpeed(_EGO_TYPE, float(levels[-1]))
        self.traffic.feed(0.0, self.cfg.traffic_chunk)
        self._advance(cfg.warmup)

    def close(self) -> None:
        import libsumo

        if libsumo.simulation.isLoaded():
            libsumo.close()

    def _now(self) -> float:
        import libsumo

        return float(libsumo.simulation.getTime())

    def _feed(self) -> None:
        self.traffic.feed(self._now(), self.cfg.traffic_chunk / 4)

    def _advance(self, seconds: float) -> None:
        import libsumo

        for _ in range(int(round(seconds / self.cfg.step_length))):
            libsumo.simulation.step()
        self._feed()

    # -- reading the ego ----------------------------------------------------------------------------
    def _view(self, approach: int) -> _JunctionView:
        if approach not in self.views:
            self.views[approach] = junction_view(self.g, approach)
        return self.views[approach]

    def obstructed(self, approach: int) -> bool:
        """A foe vehicle inside the junction ahead, or about to enter it on a foe link."""
        import libsumo

        view = self._view(approach)
        for lane in view.foe_internal:
            if libsumo.lane.getLastStepVehicleNumber(lane):
                return True
        gcfg = self.g.config
        for lane, targets in view.foe_approach.items():
            length = libsumo.lane.getLength(lane)
            for veh in libsumo.lane.getLastStepVehicleIDs(lane):
                gap = length - libsumo.vehicle.getLanePosition(veh)
                if gap > gcfg.obstruction_distance:
                    continue
                speed = max(libsumo.vehicle.getSpeed(veh), _MIN_SPEED)
                if gap / speed > gcfg.obstruction_lookahead:
                    continue
                route = libsumo.vehicle.getRoute(veh)
                i = libsumo.vehicle.getRouteIndex(veh)
                if i + 1 < len(route) and route[i + 1] in targets:
                    return True
        return False

    def protected(self, ego: str, approach: int, nxt: int) -> bool:
        """The ego's next link (into approach ``nxt``) is M/O, or shows a green G right now."""
        import libsumo

        last = self.g.route_edges(approach)[-1]
        first = self.g.route_edges(nxt)[0] if nxt >= 0 else ""
        lane_now = libsumo.vehicle.getLaneID(ego)
        n_lanes = libsumo.edge.getLaneNumber(last)
        lanes = [f"{last}_{i}" for i in range(n_lanes)]
        if lane_now in lanes:
            lanes.remove(lane_now)
            lanes.insert(0, lane_now)
        for lane in lanes:
            for link in libsumo.lane.getLinks(lane):
                to_lane, state = link[0], link[5]
                if to_lane[: to_lane.rfind("_")] == first:
                    return state in PROTECTED_LINKS
        return False

    def _where(self, ego: str) -> tuple[int, float] | None:
        import libsumo

        return self.g.locate(libsumo.vehicle.getRoadID(ego), libsumo.vehicle.getLanePosition(ego))

    def _at_goal(self, goal: int, loc: tuple[int, float] | None) -> bool:
        if loc is None:
            return False
        k, dist = loc
        return int(self.graph.to_junction[k]) == self.junction_of_goal[goal] and self.g.at_stop_line(k, dist)

    # -- planning the route ---------------------------------------------------------------------------
    def predict_turn(self, goal: int, approach: int, o: int, pr: int, s: int) -> int:
        """The approach the policy turns into at ``approach``'s stop line, from the state there
        closest to the given one in which it crosses."""
        layout = self.g.layout
        top = int(self.g.road.top_speed[approach])
        speeds = [min(s, top), *range(min(s, top) - 1, -1, -1), *range(min(s, top) + 1, top + 1)]
        for oo, pp in ((o, pr), (0, pr), (o, 1 - pr), (0, 1 - pr)):
            for ss in speeds:
                state = int(layout.encode(goal, approach, oo, pp, ss, layout.num_positions - 1))
                action, live = self.g.act(self.policy, state)
                if self.env.mdp.terminal[live]:
                    continue
                if self.g.target_speed(live, action) > 0:
                    nxt = self.g.next_approach(approach, action)
                    if nxt >= 0:
                        return nxt
        offered = self.graph.movements[approach]
        return int(offered[offered >= 0][0])

    def extend_plan(self, goal: int, approach: int, plan: list[int], o: int, pr: int, s: int) -> None:
        """Fill ``plan`` up to ``plan_depth`` approaches (none beyond the goal)."""
        goal_j = self.junction_of_goal[goal]
        chain = [approach, *plan]
        while len(plan) < self.cfg.plan_depth and int(self.graph.to_junction[chain[-1]]) != goal_j:
            first = len(plan) == 0
            nxt = self.predict_turn(goal, chain[-1], o if first else 0, pr if first else 0, s)
            plan.append(nxt)
            chain.append(nxt)

    def route_for(self, approach: int, edge: str, plan: list[int]) -> tuple[str, ...]:
        chain = self.g.route_edges(approach)
        rest = chain[chain.index(edge) :] if edge in chain else chain[-1:]
        out = list(rest)
        for k in plan:
            out.extend(self.g.route_edges(k))
        return tuple(out)

    # -- one episode ----------------------------------------------------------------------------------
    def episode(self, number: int, rng: np.random.Generator) -> _Episode:
        import libsumo

        g, cfg, out = self.g, self.cfg, _Episode()
        goal, start = g.sample_trip(rng)
        ego = f"ego{number}"
        plan: list[int] = []
        self.extend_plan(goal, start, plan, 0, 0, 0)
        route = self.route_for(start, g.route_edges(start)[-1], plan)
        libsumo.route.add(f"{ego}_r0", list(route))
        last_len = libsumo.lane.getLength(f"{route[0]}_0")
        libsumo.vehicle.add(
            ego,
            f"{ego}_r0",
            typeID=_EGO_TYPE,
            departLane="best",
            departPos=f"{max(last_len - 0.1, 0.0):g}",
            departSpeed="0",
        )
        waited = 0.0
        while ego not in libsumo.vehicle.getIDList():
            if waited >= cfg.insert_timeout:
                out.unstarted = True
                libsumo.vehicle.remove(ego)
                self._feed()
                return out
            self._advance(cfg.step_length)
            waited += cfg.step_length
        libsumo.vehicle.setSpeedMode(ego, cfg.ego_speed_mode)
        libsumo.vehicle.subscribeContext(
            ego,
            libsumo.constants.CMD_GET_VEHICLE_VARIABLE,
            cfg.emergency_radius,
            [libsumo.constants.VAR_ACCELERATION],
        )
        t0 = self._now()
        braking: set[str] = set()
        approach, dist = start, float(g.graph.length[start])
        for _ in range(self.env.max_steps):
            loc = self._where(ego)
            if loc is not None:
                if loc[0] != approach:
                    plan = plan[1:] if plan and plan[0] == loc[0] else []
                approach, dist = loc
            if self._at_goal(goal, (approach, dist)):
                out.success, out.travel_time = True, self._now() - t0
                break
            speed = float(libsumo.vehicle.getSpeed(ego))
            near = g.in_near_zone(approach, dist)
            o = near and self.obstructed(approach)
            s_level = g.speed_level(speed)
            self.extend_plan(goal, approach, plan, int(o), 0, s_level)
            pr = self.protected(ego, approach, plan[0] if plan else -1)
            state = g.state(goal, approach, o, pr, speed, dist)
            action, live = g.act(self.policy, state)
            out.model_violations += int(self.env.constraints[live, action])
            target = g.target_speed(live, action)
            if g.at_stop_line(approach, dist) and target > 0:
                nxt = g.next_approach(approach, action)
                if nxt >= 0 and (not plan or plan[0] != nxt):
                    plan = [nxt]
                    self.extend_plan(goal, approach, plan, 0, 0, s_level)
            edge = libsumo.vehicle.getRoadID(ego)
            if not edge.startswith(":"):
                wanted = self.route_for(approach, edge, plan)
                if tuple(libsumo.vehicle.getRoute(ego))[libsumo.vehicle.getRouteIndex(ego) :] != wanted:
                    try:
                        libsumo.vehicle.setRoute(ego, list(wanted))
                    except libsumo.TraCIException:
                        pass  # SUMO keeps the old route; the next decision tries again
            # One decision period: a linear speed ramp to the target (the MDP's modulation).
            max_decel, v_prev, gone = 0.0, speed, False
            for i in range(1, self.substeps + 1):
                libsumo.vehicle.setSpeed(ego, speed + (target - speed) * i / self.substeps)
                libsumo.simulation.step()
                if any(ego in (c.collider, c.victim) for c in libsumo.simulation.getCollisions()):
                    out.collision = True
                if ego in libsumo.simulation.getStartingTeleportIDList():
                    out.teleport = True
                if ego not in libsumo.vehicle.getIDList():
                    gone = True
                    break
                results = libsumo.vehicle.getContextSubscriptionResults(ego)
                for veh, values in results.items():
                    if veh == ego:
                        continue
                    if values[libsumo.constants.VAR_ACCELERATION] < -cfg.emergency_decel:
                        if veh not in braking:
                            braking.add(veh)
                            out.emergency_brakes += 1
                    else:
                        braking.discard(veh)
                v = float(libsumo.vehicle.getSpeed(ego))
                max_decel = max(max_decel, (v_prev - v) / cfg.step_length)
                v_prev = v
                if self._at_goal(goal, self._where(ego)):
                    break
            speed_after = v_prev
            c1, c2 = g.violations(approach, dist, o, speed_after, max_decel)
            out.c1 += int(c1)
            out.c2 += int(c2)
            out.violations += int(c1 or c2)
            out.steps += 1
            out.near_steps += int(near)
            out.obstructed_steps += int(o)
            if gone:
                if not (out.collision or out.teleport) and self._arrived_at_goal(goal, approach, plan):
                    out.success, out.travel_time = True, self._now() - t0
                break
            if out.collision or out.teleport:
                break
            self._feed()
        if ego in libsumo.vehicle.getIDList():
            if not out.success:
                loc = self._where(ego)
                if self._at_goal(goal, loc):
                    out.success, out.travel_time = True, self._now() - t0
            libsumo.vehicle.unsubscribeContext(
                ego, libsumo.constants.CMD_GET_VEHICLE_VARIABLE, cfg.emergency_radius
            )
            libsumo.vehicle.remove(ego)
        self._feed()
        return out

    def _arrived_at_goal(self, goal: int, approach: int, plan: list[int]) -> bool:
        """The ego left the simulation at the end of its route, which ends at the goal's stop line."""
        last = plan[-1] if plan else approach
        return int(self.graph.to_junction[last]) == self.junction_of_goal[goal]


def sumo_rollouts(
    env: Environment,
    policy: np.ndarray,
    *,
    episodes: int,
    seed: int,
    config: SumoLoopConfig | None = None,
    grounding: GroundingConfig | None = None,
    progress: bool = False,
) -> dict:
    """Deploy a policy on the AV environment's network in SUMO, ``episodes`` ego trips in one
    simulation with background traffic (see module docstring).

    Args:
        env: An AV environment; its network file is simulated.
        policy: Deterministic policy, int [S] (e.g. :func:`~av_clpf.core.deployment.deployment_policy`).
        episodes: Ego trips, run one after another.
        seed: Seeds the trips, the background traffic and SUMO; same seed, same numbers.
        config: The SUMO world; default :class:`SumoLoopConfig`.
        grounding: Thresholds of the continuous constraints and of obstruction.
        progress: Show a progress bar over episodes (on a terminal only).

    Returns:
        Per-episode means: ``violations`` (decision steps with constraint 1 or 2) with
        ``violations_ci95``, ``c1``, ``c2``, ``reward`` (``-decision_period`` per decision step)
        with ``reward_ci95``, ``success`` (fraction reaching the goal), ``collisions`` (ego
        involved), ``emergency_brakes`` (other vehicles near the ego), ``travel_time`` (seconds,
        over successful episodes), ``steps``, ``episodes``; and diagnostics ``obstructed`` (share
        of near-zone decisions that saw an obstruction), ``teleports`` and ``unstarted`` (ego
        never inserted).
    """
    from tqdm.auto import tqdm

    config = config or SumoLoopConfig()
    g = Grounding(env, grounding)
    rng = np.random.default_rng([int(seed), 5])
    results: list[_Episode] = []
    bar = tqdm(
        total=episodes,
        desc=f"SUMO {env.name}",
        disable=not (progress and sys.stderr.isatty()),
        dynamic_ncols=True,
    )
    for block, first in enumerate(range(0, episodes, config.episodes_per_simulation)):
        with tempfile.TemporaryDirectory(prefix="av-clpf-sumo-") as folder:
            loop = _ClosedLoop(env, policy, g, config, _seed(seed, 11, block), Path(folder))
            loop.start()
            try:
                for i in range(first, min(first + config.episodes_per_simulation, episodes)):
                    results.append(loop.episode(i, rng))
                    bar.update()
            finally:
                loop.close()
    bar.close()
    return summarize(results, float(g.av.decision_period))


def summarize(results: list[_Episode], decision_period: float) -> dict:
    """The summary dict of :func:`sumo_rollouts` from per-episode tallies."""

    def arr(name: str) -> np.ndarray:
        return np.array([getattr(r, name) for r in results], np.float64)

    ok = arr("success") > 0
    times = arr("travel_time")
    near = arr("near_steps").sum()
    out = episode_summary(
        arr("violations"),
        -decision_period * arr("steps"),
        c1=arr("c1"),
        c2=arr("c2"),
        success=ok,
        collisions=arr("collision"),
        emergency_brakes=arr("emergency_brakes"),
        steps=arr("steps"),
        teleports=arr("teleport"),
        unstarted=arr("unstarted"),
        model_violations=arr("model_violations"),
    )
    out["travel_time"] = float(times[ok].mean()) if ok.any() else float("nan")
    out["obstructed"] = float(arr("obstructed_steps").sum() / near) if near else 0.0
    return out
