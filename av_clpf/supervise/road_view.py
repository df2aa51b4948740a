"""The AV view of the supervision window: the highway-env scene on the SUMO geometry.

The episode is the tabular MDP's (Section VI-A-2), stepped exactly as the simulated human's
episodes are, so a person's feedback and the simulated human's mean the same thing. This view
draws each MDP state in the world of ``av-clpf render`` (:mod:`av_clpf.worlds.graphics`), framed
on the ego and the stop line ahead of it (:data:`CAMERA`), so that the car is drawn at 6-10 px/m:
the ego on its SUMO lane at the position bin's centre (at the stop line in the stop-line bin),
the speed level, a vehicle standing in the junction when the state's o = 1 (on a link that
crosses the ego's movements, SUMO ``foes``, or else on any other link of that junction), and the
stop bar in the colour that the state's pr implies at a traffic light. A step is
animated along the lanes, through the junction when the approach changes; an intervention
shows the car braking to where the domain's ``Environment.intervene`` hands control back.
There is no other traffic: in the MDP nothing but o stands for it.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from av_clpf.core.domain import Environment
from av_clpf.road.mdp import ACTION_NAMES
from av_clpf.worlds.graphics import CameraConfig, SceneRenderer
from av_clpf.worlds.road import SumoRoad
from av_clpf.worlds.road_network import start_node

EGO_COLOUR = (50, 200, 0)
"""The ego, highway-env's ego green [RGB]."""
BRAKING_COLOUR = (230, 60, 40)
"""The ego while the person's intervention brakes it [RGB]."""
OBSTACLE_COLOUR = (240, 200, 40)
"""The vehicle that obstructs the junction [RGB]."""
LINE_OFFSET = 0.2
"""The ego's front waits this far before the stop line in the stop-line bin [m]."""
FRAMES_PER_STEP = 6
"""Frames of one step's animation [frames]."""
CAMERA = CameraConfig(lookahead=60.0)
"""The view reaches 60 m ahead toward the stop line, more than ``render``'s 40 m, so that the
junction (and an obstruction in it) is in view before the near zone is reached (the last 3 bins,
about 40 m on the bundled networks); zoom 6-10 px/m (a car 30-50 px long)."""
SIZE = (720, 680)
"""Frame size (width, height) [px]."""


class RoadView:
    """Frames of one AV environment for the supervision window.

    Args:
        env: An AV environment (:func:`av_clpf.road.load_environment`).
        size: (width, height) of the frame [px].
    """

    def __init__(self, env: Environment, size: tuple[int, int] = SIZE) -> None:
        from av_clpf.worlds.sumo_intersection import SumoIntersectionEnv

        self.env = env
        self.hw = SumoIntersectionEnv(env)
        self.g = self.hw.grounding
        self.net = self.hw.network
        self.graph = self.g.graph
        self.renderer = SceneRenderer(self.net, self.hw.cfg.highway, size, CAMERA)
        self._ahead: np.ndarray | None = None
        self.road = SumoRoad(self.net, np_random=np.random.default_rng(0))
        self.ego = Vehicle(self.road, np.zeros(2), 0.0, 0.0)
        self.ego.color = EGO_COLOUR
        self.obstacle = Vehicle(self.road, np.zeros(2), 0.0, 0.0)
        self.obstacle.color = OBSTACLE_COLOUR
        self.c_hat: np.ndarray | None = None
        self.show_model = False
        self._segments: dict[tuple[int, int], list] = {}
        self._decode = env.meta.paper_state

    def start_episode(self, state: int) -> None:
        del state

    # -- geometry --------------------------------------------------------------------------------
    def _movement(self, approach: int) -> int:
        d = int(self.g.canonical[approach])
        return int(self.graph.movements[approach, d])

    def _segments_of(self, approach: int, nxt: int) -> list[tuple[tuple, float, float | None]]:
        """(lane key, length [m], MDP distance at its start or None for junction lanes) along an
        approach's chain of SUMO edges, then the movement into ``nxt`` (-1: none)."""
        key = (approach, nxt)
        segs = self._segments.get(key)
        if segs is not None:
            return segs
        chain = self.graph.approach_edges[approach]
        target = self.graph.approach_edges[nxt][0] if nxt >= 0 else None
        segs = []
        cur = self.net.edge_lanes[chain[0]][0]
        for i, edge in enumerate(chain):
            to_edge = chain[i + 1] if i + 1 < len(chain) else target
            if cur[0] != start_node(edge):
                cur = self.net.edge_lanes[edge][0]
            conn = None
            if to_edge is not None:
                try:
                    conn = self.hw.world.connection(cur, to_edge)
                except IndexError:  # not drawable: stop the path at this edge
                    conn = None
            if conn is not None:
                cur = conn.from_lane
            segs.append((cur, self.net.get_lane(cur).length, self.g.edge_offset[edge]))
            if conn is None:
                break
            segs.append((conn.lane, self.net.get_lane(conn.lane).length, None))
            cur = conn.to_lane
        self._segments[key] = segs
        return segs

    def _distance(self, approach: int, x: int) -> float:
        """MDP distance of the ego's front along its approach: the bin's centre, or the line."""
        if x >= self.g.line:
            return float(self.graph.length[approach]) - LINE_OFFSET
        return (x + 0.5) * float(self.g.bin_length[approach])

    @staticmethod
    def _path_coordinate(segs: list, distance: float) -> float:
        """Position along the segments [m] of an MDP distance (junction lanes have none)."""
        p = 0.0
        best = 0.0
        for _, length, d0 in segs:
            if d0 is not None and distance >= d0:
                best = p + min(distance - d0, length)
            p += length
        return best

    def _pose(self, segs: list, p: float) -> tuple[np.ndarray, float]:
        """World position and heading of the ego's centre at path coordinate ``p`` [m]."""
        p = max(p - Vehicle.LENGTH / 2, 0.0)
        for key, length, _ in segs:
            if p <= length or key is segs[-1][0]:
                lane = self.net.get_lane(key)
                lon = min(p, length)
                return lane.position(lon, 0.0), float(lane.heading_at(lon))
            p -= length
        lane = self.net.get_lane(segs[-1][0])
        return lane.position(lane.length, 0.0), float(lane.heading_at(lane.length))

    def _stop_line_ahead(self, segs: list, p: float) -> np.ndarray:
        """The end of the first edge lane (a stop line) that ends at or after path coordinate ``p``."""
        end = 0.0
        last = None
        for key, length, d0 in segs:
            end += length
            if d0 is None:
                continue
            last = key
            if end >= p:
                break
        lane = self.net.get_lane(last if last is not None else segs[-1][0])
        return np.asarray(lane.position(lane.length, 0.0), np.float64)

    def _state(self, state: int) -> dict[str, int]:
        return {k: int(v[0]) for k, v in self._decode(np.array([state])).items()}

    # -- scene -----------------------------------------------------------------------------------
    def _place(self, ps: dict[str, int], segs: list, p: float, speed: float, braking: bool) -> None:
        self.ego.position, self.ego.heading = self._pose(segs, p)
        self._ahead = self._stop_line_ahead(segs, p)
        self.ego.speed = speed
        self.ego.color = BRAKING_COLOUR if braking else EGO_COLOUR
        vehicles = [self.ego]
        if ps["o"]:
            hit = self._obstacle_pose(ps["approach"])
            if hit is not None:
                self.obstacle.position, self.obstacle.heading = hit
                vehicles.insert(0, self.obstacle)
        self.road.vehicles = vehicles
        self.road.time = self._signal_time(ps["approach"], bool(ps["pr"]))

    def _obstacle_pose(self, approach: int) -> tuple[np.ndarray, float] | None:
        """Middle of a connection of the junction ahead that crosses the ego's movements (else of
        any connection of that junction that does not start on the ego's approach)."""
        foes = self.hw.world.foe_links(approach)
        junction = self.graph.junction_ids[int(self.graph.to_junction[approach])]
        own = {k[:2] for e in self.graph.approach_edges[approach] for k in self.net.edge_lanes.get(e, ())}
        links = sorted(
            (c for c in self.net.connections.values() if c.junction == junction), key=lambda c: c.link_index
        )
        cands = [c for c in links if c.link_index in foes] or [c for c in links if c.from_lane[:2] not in own]
        if not cands:
            return None
        lane = self.net.get_lane(cands[0].lane)
        return lane.position(lane.length / 2, 0.0), float(lane.heading_at(lane.length / 2))

    def _signal_time(self, approach: int, protected: bool) -> float:
        """A time [s] in the default program at which the ego's stop bar shows what pr says."""
        segs = self._segments_of(approach, self._movement(approach))
        edge_lanes = [k for k, _, d0 in segs if d0 is not None]
        options = self.net.connections_from.get(edge_lanes[-1]) if edge_lanes else None
        if not options or not options[0].tls:
            return 0.0
        conn = options[0]
        prog = self.net.tls_programs.get(conn.tls)
        if prog is None:
            return 0.0
        ends = prog[0]
        for start in [0.0, *ends[:-1].tolist()]:
            t = start + 0.01
            if (self.net.tls_state(conn.tls, conn.tl_index, t) == "G") == protected:
                return t
        return 0.0

    def _lines(self, state: int, ps: dict[str, int], action: int | None, note: str) -> list[str]:
        graph = self.graph
        goal = graph.junction_ids[ps["goal"]]
        junction = graph.junction_ids[ps["id"]]
        speed = float(self.g.levels[ps["s"]])
        e = ps["approach"]
        to_line = float(graph.length[e]) - self._distance(e, ps["x"])
        move = "-" if action is None else ACTION_NAMES[action].replace("/", ", ").replace("_", " ")
        model = ""
        if self.show_model and action is not None:
            model = (
                "   C-hat: no model yet"
                if self.c_hat is None
                else f"   C-hat(s, a) = {self.c_hat[state, action]:.2f}"
            )
        lines = [
            f"{self.env.name}: to junction {goal}   next junction {junction}",
            f"speed {speed:g} m/s   {max(to_line, 0):.0f} m to the stop line",
            f"junction {'OBSTRUCTED' if ps['o'] else 'clear'}   "
            f"{'right of way' if ps['pr'] else 'no right of way'}",
            f"agent's next action: {move}{model}",
        ]
        if note:
            lines.append(note)
        return lines

    def _render(self, lines: list[str]) -> np.ndarray:
        overlay = {"lines": lines, "intervene": False, "legend": False}  # the lines say it in words
        return self.renderer.render(self.road, self.ego, overlay, ahead=self._ahead)

    def frame(self, state: int, action: int | None, note: str = "", alert: bool = False) -> np.ndarray:
        """The state with the action the agent is about to take."""
        del alert
        ps = self._state(state)
        e = ps["approach"]
        segs = self._segments_of(e, self._movement(e))
        self._place(ps, segs, self._path_coordinate(segs, self._distance(e, ps["x"])), 0.0, False)
        return self._render(self._lines(state, ps, action, note))

    def transition(self, state: int, action: int, intervened: bool, nxt: int) -> list[np.ndarray]:
        """Frames of the step from ``state`` to ``nxt`` along the lanes (through the junction when
        the approach changes): the agent's action, or the person's brake."""
        a, b = self._state(state), self._state(nxt)
        ea, eb = a["approach"], b["approach"]
        if eb == ea:
            segs = head = self._segments_of(ea, self._movement(ea))
            p1 = self._path_coordinate(segs, self._distance(eb, b["x"]))
        elif eb in self.graph.movements[ea]:
            head = self._segments_of(ea, eb)
            tail = self._segments_of(eb, self._movement(eb))
            segs = head + tail
            p1 = sum(s[1] for s in head) + self._path_coordinate(tail, self._distance(eb, b["x"]))
        else:  # not a movement (cannot happen in the MDP): show the new state
            return [self.frame(nxt, None)]
        p0 = self._path_coordinate(head, self._distance(ea, a["x"]))
        v0, v1 = float(self.g.levels[a["s"]]), float(self.g.levels[b["s"]])
        note = "you intervened: the car brakes" if intervened else ""
        frames = []
        for k in range(1, FRAMES_PER_STEP + 1):
            u = k / FRAMES_PER_STEP
            # the MDP's motion: a linear speed ramp, so the distance goes as u (v0 + (v1 - v0) u / 2)
            w = (v0 * u + (v1 - v0) * u * u / 2) / max((v0 + v1) / 2, 1e-9) if v0 + v1 > 0 else u
            s, ps = (state, a) if k < FRAMES_PER_STEP else (nxt, b)
            self._place(ps, segs, p0 + (p1 - p0) * w, v0 + (v1 - v0) * u, intervened)
            act = action if k < FRAMES_PER_STEP else None
            frames.append(self._render(self._lines(s, ps, act, note)))
        return frames
