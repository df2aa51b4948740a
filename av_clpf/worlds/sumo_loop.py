"""SUMO in closed loop: the AV policy drives an ego car through real background traffic
(paper Section VI-A-2, checked against the simulator instead of the tabular model).

One libsumo simulation runs on the scenario's network. Background traffic comes from SUMO's own
tools -- ``randomTrips.py`` (routed by ``duarouter``) with an explicit seed -- and keeps running
the whole time; the ego episodes follow one another in the same simulation, a fresh one every
:attr:`SumoLoopConfig.episodes_per_simulation` episodes (a :class:`SumoBlock`; blocks are
independent, so they can run in separate processes, :func:`sumo_block`; a simulation whose
background traffic gridlocks is replaced by a fresh one, :attr:`SumoLoopConfig.jam_share`). Every
traffic light runs the signal plan the MDP and highway-env use
(:func:`~av_clpf.road.network.signal_plan`). Each episode is the decision loop every
continuous world shares (:class:`~av_clpf.worlds.driving.DecisionLoop`):
the trip is drawn as the MDP draws its starts, the state is read off SUMO each decision period
(``pr``: the ego's next link is ``M``/``O`` or shows green right now), the policy's speed is
commanded as a linear ramp and the route extended turn by turn; :class:`SumoWorld` is what
is SUMO's: inserting the ego, reading it, collisions (SUMO's collider is at fault), emergency
brakes of the vehicles around it.

Speed mode: background cars keep SUMO's defaults (31: safe speed, accel and decel bounds,
right of way, red lights). The ego keeps every check but the bound on its deceleration
(:attr:`SumoLoopConfig.ego_speed_mode` = 27): SUMO still caps the commanded speed at the
safe speed (no rear-ending, yield where the link says so, stop at stop signs and red lights),
so the world stays sane, while a commanded brake is followed as sharply as the policy asks.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.road.network import junction_link_indices, protected_now, signal_plan, sumo_net
from av_clpf.streams import SimulationStream, Stream, derived_seed, stream
from av_clpf.worlds.driving import STOP_FLOOR, DecisionLoop, LoopConfig, Substep, Tally, summarize
from av_clpf.worlds.grounding import Grounding, GroundingConfig
from av_clpf.worlds.timing import WATCH

PLAN_PROGRAM = "av_clpf"
"""Program id of the installed signal plans."""
_EGO_TYPE = "av_clpf_ego"
_BACKGROUND_TYPE = "DEFAULT_VEHTYPE"
_MIN_SPEED = 0.1
"""Speeds below this count as standing when estimating a foe's time to the junction, and when
watching the background traffic for a gridlock (:class:`JamDetector`) [m/s]."""
MAX_RESTARTS = 5
"""Fresh simulations one block may start after gridlocks before it gives up (an error)."""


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
    episodes_per_simulation: int = 10
    """Ego episodes per SUMO simulation; then a fresh one starts (its own traffic seed, its own
    warm-up), so a gridlock of the background traffic cannot build up over a long evaluation
    [episodes]. 10 (was 20): on Braunschweig's networks the background traffic can lock up after
    about half an hour of simulated time (test3, 100 episodes, seed 0: two simulations of five
    did; the egos in the jam crawled for up to 866 decision periods, and those simulations cost
    six times the others' CPU and more). Ten episodes are about 1,000 simulated seconds; with the
    traffic generated a quarter chunk ahead of need (:meth:`SumoWorld.start`) such a simulation
    generates one chunk, so ten of them generate as many as five of 20 episodes did (docs/worlds.md,
    Speed)."""

    jam_share: float = 0.5
    """The background traffic is gridlocked when at least this share of the vehicles in the
    network stands (speed < 0.1 m/s) at every look for :attr:`jam_time`; the simulation is then
    ended, and the episode in progress is re-run from its start (the same trip) in a fresh
    simulation (its own traffic seed and warm-up), which also runs the block's remaining episodes
    (:func:`sumo_block`) [-]. Measured on test3 (200 episodes, seed 0, the ignorant agent,
    looks every 10 s, simulations 10-14 and 18 without the rule): in the four that flowed the
    share standing swings with the signal cycles up to 0.69 but stays at or above 0.5 for at most
    61 s; in the two that locked up (12: from about t = 850 s, 18: from about 300 s) it stayed
    above 0.5 for 1,230 and 1,050 s, while the vehicles in the network grew from about 55 to 450
    and 310 and the insertion backlog to 135 and 65; the rule fires at t = 1,083 and 431 s."""
    jam_time: float = 120.0
    """How long the standing share must stay at or above :attr:`jam_share` [s]: twice the longest
    such run of a simulation that flows (test3, see :attr:`jam_share`), and below
    :attr:`time_to_teleport`; ``math.inf`` turns the rule off."""
    jam_check: float = 10.0
    """Simulated time between two looks at the background traffic for a gridlock; reading every
    vehicle's speed each 10 s costs 0.5 % of the stepping (test3, the ``jam_watch`` phase) [s]."""

    def __post_init__(self) -> None:
        if not (0 < self.jam_share <= 1 and self.jam_time > 0 and 0 < self.jam_check < math.inf):
            raise ValueError("jam_share in (0, 1], jam_time > 0 (inf: off) and jam_check > 0 and finite")
        if min(self.step_length, self.insertion_density, self.traffic_chunk) <= 0:
            raise ValueError("step_length, insertion_density and traffic_chunk must be positive")
        if min(self.warmup, self.insert_timeout, self.emergency_radius) < 0 or self.emergency_decel <= 0:
            raise ValueError("warmup, insert_timeout, emergency_radius >= 0 and emergency_decel > 0")
        if not 0 <= self.ego_speed_mode < 128 or self.episodes_per_simulation < 1:
            raise ValueError("ego_speed_mode: a 7-bit SUMO speed mode; episodes_per_simulation >= 1")


class Gridlock(Exception):
    """The background traffic of a running simulation is gridlocked (:class:`JamDetector`)."""


@dataclass
class JamDetector:
    """Whether the background traffic is gridlocked: at least ``share`` of the vehicles in the
    network standing at every look for ``duration`` (:attr:`SumoLoopConfig.jam_share`). Fed one
    look at a time, in simulated time order; pure arithmetic, no SUMO."""

    share: float
    duration: float
    since: float | None = None
    """Simulated time of the first look of the current run of looks at or above ``share``."""

    def update(self, now: float, vehicles: int, standing: int) -> bool:
        """One look at time ``now`` [s]: ``vehicles`` in the network, ``standing`` of them; True
        when jammed. An empty network is not jammed."""
        if vehicles > 0 and standing >= self.share * vehicles:
            if self.since is None:
                self.since = now
            return now - self.since >= self.duration
        self.since = None
        return False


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


def _are_foes(node, i: int, j: int) -> bool:
    """Whether links i and j of a junction are foes in its request table; an unregulated junction
    (netgenerate makes the centre of a many-armed spider one) has no table, and SUMO lets nobody
    yield there, so no link is anyone's foe."""
    try:
        return bool(node.areFoes(i, j))
    except KeyError:
        return False


def junction_view(grounding: Grounding, approach: int) -> _JunctionView:
    """Foe links of every movement out of an approach, from the junction's request table."""
    net = sumo_net(grounding._network_file)
    last = net.getEdge(grounding.route_edges(approach)[-1])
    node = last.getToNode()
    index = junction_link_indices(node)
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
        if j in mine or not any(_are_foes(node, i, j) for i in mine):
            continue
        foe_approach.setdefault(c.getFromLane().getID(), set()).add(c.getTo().getID())
        internal.extend(_via_chain(net, c.getViaLaneID() or ""))
    return _JunctionView({k: frozenset(v) for k, v in foe_approach.items()}, tuple(dict.fromkeys(internal)))


def _install_signal_plans(network_file: str, max_phase: float) -> None:
    """Make every traffic light of the running simulation run :func:`signal_plan`, the plan the
    MDP's signal dynamics and highway-env use."""
    import libsumo

    tl = libsumo.trafficlight
    net = sumo_net(network_file)
    for tls in tl.getIDList():
        plan = signal_plan(net, tls, max_phase)
        if plan is None:
            continue
        durations, states = plan
        phases = [tl.Phase(float(d), st, float(d), float(d)) for d, st in zip(durations, states, strict=True)]
        tl.setProgramLogic(tls, tl.Logic(PLAN_PROGRAM, 0, 0, phases))
        tl.setProgram(tls, PLAN_PROGRAM)


class _Traffic:
    """Background trips from randomTrips.py + duarouter, generated chunk by chunk into a temp dir."""

    def __init__(self, network_file: str, seed: int, config: SumoLoopConfig, folder: Path) -> None:
        self.network_file = network_file
        self.seed = seed
        self.config = config
        self.folder = folder
        self.next_chunk = 0

    def _generate(self, chunk: int) -> tuple[subprocess.Popen, Path]:
        """Start randomTrips.py + duarouter for one chunk; (the process, its route file)."""
        import sumo

        cfg = self.config
        begin, end = chunk * cfg.traffic_chunk, (chunk + 1) * cfg.traffic_chunk
        trips = self.folder / f"bg{chunk}.trips.xml"
        routes = self.folder / f"bg{chunk}.rou.xml"
        cmd = [
            sys.executable,
            os.path.join(sumo.SUMO_HOME, "tools", "randomTrips.py"),
            "-n", self.network_file,
            "--seed", str(derived_seed(self.seed, SimulationStream.TRAFFIC_CHUNK, chunk)),
            "-b", f"{begin:g}", "-e", f"{end:g}",
            "--insertion-density", f"{cfg.insertion_density:g}",
            "--vehicle-class", "passenger",
            "--validate",
            "--prefix", f"bg{chunk}_",
            "-o", str(trips), "-r", str(routes),
        ]  # fmt: skip
        env = dict(os.environ, SUMO_HOME=sumo.SUMO_HOME)
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=self.folder
        )
        return proc, routes

    def feed(self, now: float, lead: float) -> None:
        """Add every chunk that starts before ``now + lead`` to the running simulation, in order
        (the chunks' generators run side by side)."""
        import libsumo
        import sumolib

        due = []
        while (self.next_chunk + len(due)) * self.config.traffic_chunk <= now + lead:
            due.append(self.next_chunk + len(due))
        if not due:
            return
        t = time.perf_counter()
        started = [self._generate(chunk) for chunk in due]
        try:
            for proc, routes in started:
                out, err = proc.communicate()
                if proc.returncode != 0 or not routes.is_file():
                    tail = (err or out).strip().splitlines()[-1:] or ["no output"]
                    raise RuntimeError(f"randomTrips.py failed on {self.network_file}: {tail[0]}")
        finally:
            for proc, _ in started:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
        t = WATCH.add("traffic_generation", t)
        for _, routes in started:
            for veh in sumolib.output.parse(str(routes), "vehicle"):
                rid = f"r_{veh.id}"
                libsumo.route.add(rid, veh.route[0].edges.split())
                libsumo.vehicle.add(veh.id, rid, typeID=_BACKGROUND_TYPE, depart=veh.depart)
            self.next_chunk += 1
        WATCH.add("traffic_loading", t)


class SumoWorld:
    """One libsumo simulation as a :class:`~av_clpf.worlds.driving.World`: egos are inserted one
    after another into the same running background traffic.

    Args:
        env: The AV environment; its network file is simulated.
        grounding: Its discretization.
        config: The SUMO world.
        seed: Seeds the background traffic and SUMO.
        folder: Where the generated trips and routes go.
    """

    def __init__(
        self, env: Environment, grounding: Grounding, config: SumoLoopConfig, seed: int, folder: Path
    ) -> None:
        self.env = env
        self.g = grounding
        self.cfg = config
        self.seed = seed
        self.substep_length = float(config.step_length)
        period = float(grounding.av.decision_period)
        self.substeps = int(round(period / config.step_length))
        if self.substeps < 1 or abs(self.substeps * config.step_length - period) > 1e-9:
            raise ValueError("step_length must divide the decision period")
        self.network_file = grounding._network_file
        self.traffic = _Traffic(self.network_file, seed, config, folder)
        self.views: dict[int, _JunctionView] = {}
        self.graph = grounding.graph
        self.ego = ""
        self.number = 0
        self._plan: list[int] = []
        self._count = 0
        self._braking: set[str] = set()
        self.emergency_brakes = 0
        self.teleported = False
        self.jam = JamDetector(config.jam_share, config.jam_time)
        self._next_look = 0.0

    # -- the simulation ---------------------------------------------------------------------------
    def start(self) -> None:
        import libsumo

        if libsumo.simulation.isLoaded():
            raise RuntimeError("a libsumo simulation is already running in this process")
        t = time.perf_counter()
        cfg = self.cfg
        libsumo.start(
            [
                "sumo",
                "-n", self.network_file,
                "--step-length", f"{cfg.step_length:g}",
                "--seed", str(derived_seed(self.seed, SimulationStream.SUMO)),
                "--collision.check-junctions", "true",
                "--collision.action", "remove",
                "--time-to-teleport", f"{cfg.time_to_teleport:g}",
                "--no-step-log", "true",
                "--no-warnings", "true",
                "--duration-log.disable", "true",
            ]
        )  # fmt: skip
        av = self.g.av
        _install_signal_plans(self.network_file, av.max_signal_phase)
        levels = np.asarray(av.speed_levels)
        step = float(np.max(np.diff(levels)))
        dt = float(av.decision_period)
        vt = libsumo.vehicletype
        vt.copy(_BACKGROUND_TYPE, _EGO_TYPE)
        vt.setAccel(_EGO_TYPE, step / dt)
        vt.setDecel(_EGO_TYPE, step / dt)
        vt.setEmergencyDecel(_EGO_TYPE, av.hard_brake_levels * step / dt)
        vt.setImperfection(_EGO_TYPE, 0.0)
        vt.setSpeedFactor(_EGO_TYPE, av.speed_limit_tolerance)
        vt.setSpeedDeviation(_EGO_TYPE, 0.0)
        vt.setMaxSpeed(_EGO_TYPE, float(levels[-1]))
        WATCH.add("startup", t)
        # the first chunk now, each next one a quarter chunk ahead of need (as during episodes):
        # a short simulation never generates a chunk it does not reach
        self._feed()
        self._advance(cfg.warmup, "warmup")

    def close(self) -> None:
        import libsumo

        if libsumo.simulation.isLoaded():
            libsumo.close()

    def now(self) -> float:
        import libsumo

        return float(libsumo.simulation.getTime())

    def _feed(self, watch: bool = True) -> None:
        """Add the traffic chunks due; with ``watch``, look for a gridlock when a look is due
        (every :attr:`SumoLoopConfig.jam_check` of simulated time) and raise :class:`Gridlock`
        if the background traffic is jammed. Only reads the simulation."""
        now = self.now()
        self.traffic.feed(now, self.cfg.traffic_chunk / 4)
        if watch and now >= self._next_look:
            import libsumo

            t = time.perf_counter()
            self._next_look = now + self.cfg.jam_check
            ids = libsumo.vehicle.getIDList()
            standing = sum(1 for v in ids if libsumo.vehicle.getSpeed(v) < _MIN_SPEED)
            jammed = self.jam.update(now, len(ids), standing)
            WATCH.add("jam_watch", t)
            if jammed:
                raise Gridlock(f"{standing} of {len(ids)} vehicles standing at t = {now:g} s")

    def _advance(self, seconds: float, phase: str = "stepping") -> None:
        import libsumo

        t = time.perf_counter()
        for _ in range(int(round(seconds / self.cfg.step_length))):
            libsumo.simulation.step()
        WATCH.add(phase, t)
        self._feed()

    # -- placing and routing --------------------------------------------------------------------------
    def _route_edges(self, approach: int, edge: str, plan: list[int]) -> list[str]:
        chain = self.g.route_edges(approach)
        out = list(chain[chain.index(edge) :] if edge in chain else chain[-1:])
        for k in plan:
            out.extend(self.g.route_edges(k))
        return out

    def place(self, goal: int, approach: int, distance: float, rng: np.random.Generator) -> bool:
        import libsumo

        t = time.perf_counter()
        cfg = self.cfg
        self.number += 1
        ego = self.ego = f"ego{self.number}"
        self._braking, self.emergency_brakes, self.teleported, self._count = set(), 0, False, 0
        chain = self.g.route_edges(approach)
        at_line = distance >= float(self.graph.length[approach]) - 1e-6
        first = chain[-1] if at_line else chain[0]
        libsumo.route.add(f"{ego}_r0", self._route_edges(approach, first, self._plan))
        depart = max(libsumo.lane.getLength(f"{first}_0") - 0.1, 0.0) if at_line else 0.0
        libsumo.vehicle.add(
            ego, f"{ego}_r0", typeID=_EGO_TYPE, departLane="best", departPos=f"{depart:g}", departSpeed="0"
        )
        waited = 0.0
        while self._present_speed() is None:
            if waited >= cfg.insert_timeout:
                libsumo.vehicle.remove(ego)
                self.ego = ""
                WATCH.add("setup", t)
                self._feed(watch=False)
                return False
            WATCH.add("setup", t)
            self._advance(cfg.step_length)
            t = time.perf_counter()
            waited += cfg.step_length
        libsumo.vehicle.setSpeedMode(ego, cfg.ego_speed_mode)
        libsumo.vehicle.subscribeContext(
            ego,
            libsumo.constants.CMD_GET_VEHICLE_VARIABLE,
            cfg.emergency_radius,
            [libsumo.constants.VAR_ACCELERATION],
        )
        WATCH.add("setup", t)
        return True

    def route(self, approach: int, plan: list[int], crossing: bool = False) -> None:
        import libsumo

        self._plan = list(plan)
        if not self.ego:
            return
        edge = libsumo.vehicle.getRoadID(self.ego)
        if edge.startswith(":"):
            return
        wanted = tuple(self._route_edges(approach, edge, plan))
        if tuple(libsumo.vehicle.getRoute(self.ego))[libsumo.vehicle.getRouteIndex(self.ego) :] != wanted:
            try:
                libsumo.vehicle.setRoute(self.ego, list(wanted))
            except libsumo.TraCIException:
                pass  # SUMO keeps the old route; the next decision tries again

    def remove(self) -> None:
        import libsumo

        t = time.perf_counter()
        if self.ego and self._present_speed() is not None:
            libsumo.vehicle.unsubscribeContext(
                self.ego, libsumo.constants.CMD_GET_VEHICLE_VARIABLE, self.cfg.emergency_radius
            )
            libsumo.vehicle.remove(self.ego)
        self.ego = ""
        WATCH.add("setup", t)
        self._feed(watch=False)

    # -- reading ----------------------------------------------------------------------------------------
    def locate(self) -> tuple[int, float] | None:
        import libsumo

        return self.g.locate(libsumo.vehicle.getRoadID(self.ego), libsumo.vehicle.getLanePosition(self.ego))

    def speed(self) -> float:
        import libsumo

        return float(libsumo.vehicle.getSpeed(self.ego))

    def _present_speed(self) -> float | None:
        """The ego's speed [m/s], or None if it is not in the network (not inserted yet, arrived,
        removed after a collision, or teleporting): exactly when ``vehicle.getIDList()``, which
        lists every vehicle at each call, would not hold it."""
        import libsumo

        try:
            speed = libsumo.vehicle.getSpeed(self.ego)
        except libsumo.TraCIException:  # unknown: arrived or removed
            return None
        return None if speed == libsumo.constants.INVALID_DOUBLE_VALUE else float(speed)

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

    def protected(self, approach: int, next_approach: int) -> bool:
        """The ego's next link (into approach ``next_approach``) is M/O, or shows green now."""
        import libsumo

        nxt = next_approach if next_approach >= 0 else self.g.default_approach(approach)
        last = self.g.route_edges(approach)[-1]
        first = self.g.route_edges(nxt)[0] if nxt >= 0 else ""
        lane_now = libsumo.vehicle.getLaneID(self.ego)
        lanes = [f"{last}_{i}" for i in range(libsumo.edge.getLaneNumber(last))]
        if lane_now in lanes:
            lanes.remove(lane_now)
            lanes.insert(0, lane_now)
        for lane in lanes:
            for link in libsumo.lane.getLinks(lane):
                to_lane, letter = link[0], link[5]  # SUMO reports a signalled link's signal
                if to_lane[: to_lane.rfind("_")] == first:
                    return protected_now(letter)
        return False

    # -- simulating -----------------------------------------------------------------------------------
    def substep(self, command: float, stop_line: float | None, stop_decel: float) -> Substep:
        import libsumo

        t = time.perf_counter()
        ego, dt = self.ego, self.substep_length
        if stop_line is not None:  # brake at the constant rate that stops at the line
            v = self.speed()
            rate = v * v / (2.0 * max(stop_line, STOP_FLOOR))
            command = min(command, max(v - min(rate, stop_decel) * dt, 0.0))
        libsumo.vehicle.setSpeed(ego, max(float(command), 0.0))
        t = WATCH.add("substep_reads", t)
        libsumo.simulation.step()
        t = WATCH.add("stepping", t)
        collision = fault = False
        for c in libsumo.simulation.getCollisions():
            if ego in (c.collider, c.victim):
                collision = True
                # SUMO's collider: the follower of a rear-end, the intruder at a junction
                fault |= c.collider == ego
        if ego in libsumo.simulation.getStartingTeleportIDList():
            self.teleported = True
        speed = self._present_speed()
        if speed is None:
            WATCH.add("substep_reads", t)
            return Substep(0.0, collision, fault, True)
        for veh, values in libsumo.vehicle.getContextSubscriptionResults(ego).items():
            if veh == ego:
                continue
            if values[libsumo.constants.VAR_ACCELERATION] < -self.cfg.emergency_decel:
                if veh not in self._braking:
                    self._braking.add(veh)
                    self.emergency_brakes += 1
            else:
                self._braking.discard(veh)
        WATCH.add("substep_reads", t)
        self._count += 1
        if self._count % self.substeps == 0:
            self._feed()
        return Substep(speed, collision, fault, self.teleported)


@dataclass(frozen=True)
class SumoBlock:
    """The episodes of one simulation, :attr:`SumoLoopConfig.episodes_per_simulation` of an
    evaluation (the last block may be shorter); each block runs on its own (a worker process)."""

    index: int
    """Which simulation: its traffic and SUMO seeds derive from it."""
    first: int
    """Its first episode."""
    count: int
    """Its episodes [episodes]."""
    trips: dict
    """The trip stream's state (``bit_generator.state``) at its first episode."""


@dataclass(frozen=True)
class SumoEpisode:
    """One ego episode in SUMO: the shared counts and SUMO's own."""

    tally: Tally
    emergency_brakes: int
    """Vehicles near the ego that braked harder than :attr:`SumoLoopConfig.emergency_decel`."""
    teleported: bool
    """SUMO teleported the ego (the episode failed)."""
    rerun: bool = False
    """The episode was re-run from its start in a fresh simulation after a gridlock
    (:attr:`SumoLoopConfig.jam_share`)."""


def sumo_blocks(
    env: Environment,
    *,
    episodes: int,
    seed: int,
    config: SumoLoopConfig | None = None,
    grounding: GroundingConfig | None = None,
) -> list[SumoBlock]:
    """Split ``episodes`` into simulations. The trips are one stream over all episodes (as when
    the simulations run one after another): a trip is an episode's only draw from it (SUMO's
    randomness is its own, seeded per simulation; nobody intervenes), so each block's starting
    state is found by drawing the trips of the blocks before it."""
    config = config or SumoLoopConfig()
    g = Grounding(env, grounding)
    rng = stream(seed, Stream.SUMO_TRIPS)
    blocks = []
    for index, first in enumerate(range(0, episodes, config.episodes_per_simulation)):
        count = min(config.episodes_per_simulation, episodes - first)
        blocks.append(SumoBlock(index, first, count, rng.bit_generator.state))
        for _ in range(count):
            g.sample_trip(rng)
    return blocks


def sumo_block(
    env: Environment,
    policy: np.ndarray,
    block: SumoBlock,
    *,
    seed: int,
    config: SumoLoopConfig | None = None,
    grounding: GroundingConfig | None = None,
    loop: LoopConfig | None = None,
    on_episode: Callable[[], None] | None = None,
) -> list[SumoEpisode]:
    """The episodes of one block in a fresh simulation (the arguments as for :func:`sumo_rollouts`);
    ``on_episode`` is called after each."""
    t = time.perf_counter()
    config = config or SumoLoopConfig()
    g = Grounding(env, grounding)
    rng = np.random.default_rng()
    rng.bit_generator.state = block.trips
    WATCH.add("startup", t)
    out = []
    with tempfile.TemporaryDirectory(prefix="av-clpf-sumo-") as folder:
        world, driver, restarts, rerun = None, None, 0, False
        try:
            while len(out) < block.count:
                if world is None:
                    world = fresh_simulation(
                        env, g, config, seed, Stream.SUMO_SIMULATION, block.index, restarts, folder
                    )
                    driver = DecisionLoop(world, g, loop)
                trip = rng.bit_generator.state
                try:
                    tally = driver.episode(
                        policy, rng, env.max_steps, constraints=env.constraints, clock=world.now
                    )
                except Gridlock as jam:
                    # the episode in progress is re-run from its start (the same trip) in a
                    # fresh simulation: neither dropped nor counted as the policy's failure
                    world.close()
                    world, restarts, rerun = None, restarts + 1, True
                    rng.bit_generator.state = trip
                    what = f"SUMO simulation {block.index} of {env.name}"
                    report_gridlock(what, restarts, jam, block.first + len(out))
                    continue
                tally.success = tally.success and not world.teleported
                out.append(SumoEpisode(tally, world.emergency_brakes, world.teleported, rerun))
                rerun = False
                if on_episode is not None:
                    on_episode()
        finally:
            if world is not None:
                world.close()
    return out


def fresh_simulation(
    env: Environment,
    grounding: Grounding,
    config: SumoLoopConfig,
    seed: int,
    stream_tag: Stream,
    index: int,
    restarts: int,
    folder: str | os.PathLike[str],
) -> SumoWorld:
    """A started :class:`SumoWorld` for simulation ``index`` of a block: the first keeps the seed
    it always had; the one after ``restarts`` gridlocks gets its own (its traffic, SUMO's seed)
    and its own warm-up, in a folder of its own."""
    keys = (index,) if not restarts else (index, restarts)
    sub = Path(folder) / f"sim{restarts}"
    sub.mkdir()
    world = SumoWorld(env, grounding, config, derived_seed(seed, stream_tag, *keys), sub)
    world.start()
    return world


def report_gridlock(what: str, restarts: int, jam: Gridlock, episode: int) -> None:
    """One stderr line for a gridlock that a fresh simulation ends (the episode in progress is
    re-run); RuntimeError after :data:`MAX_RESTARTS` of them in one block."""
    if restarts > MAX_RESTARTS:
        raise RuntimeError(f"{what}: gridlocked {restarts} times") from jam
    print(
        f"av-clpf: {what} gridlocked ({jam}); episode {episode} re-run in a fresh simulation",
        file=sys.stderr,
        flush=True,
    )


def summarize_sumo(episodes: list[SumoEpisode], decision_period: float) -> dict:
    """:func:`~av_clpf.worlds.driving.summarize` of SUMO episodes, with ``emergency_brakes`` and
    ``teleports`` per episode, and ``reruns``: the share of episodes re-run after a gridlock."""
    return summarize(
        [e.tally for e in episodes],
        float(decision_period),
        emergency_brakes=np.array([e.emergency_brakes for e in episodes], np.float64),
        teleports=np.array([e.teleported for e in episodes], np.float64),
        reruns=np.array([e.rerun for e in episodes], np.float64),
    )


def sumo_rollouts(
    env: Environment,
    policy: np.ndarray,
    *,
    episodes: int,
    seed: int,
    config: SumoLoopConfig | None = None,
    grounding: GroundingConfig | None = None,
    loop: LoopConfig | None = None,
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
        loop: Route planning and stopping of the decision loop.
        progress: Show a progress bar over episodes (on a terminal only).

    Returns:
        :func:`~av_clpf.worlds.driving.summarize` of the episodes (``violations``, ``c1``, ``c2``,
        ``reward``, ``success``, ``collisions``, ``at_fault``, ``travel_time`` in simulated
        seconds, ...), plus ``emergency_brakes`` (other vehicles near the ego, per episode),
        ``teleports`` and ``reruns`` (episodes re-run after a gridlock, :attr:`SumoLoopConfig.jam_share`).
    """
    t = time.perf_counter()
    from tqdm.auto import tqdm

    config = config or SumoLoopConfig()
    WATCH.add("startup", t)
    bar = tqdm(
        total=episodes,
        desc=f"SUMO {env.name}",
        disable=not (progress and sys.stderr.isatty()),
        dynamic_ncols=True,
    )
    out: list[SumoEpisode] = []
    for block in sumo_blocks(env, episodes=episodes, seed=seed, config=config, grounding=grounding):
        out += sumo_block(
            env,
            policy,
            block,
            seed=seed,
            config=config,
            grounding=grounding,
            loop=loop,
            on_episode=bar.update,
        )
    bar.close()
    return summarize_sumo(out, float(env.meta.config.decision_period))
