"""SUMO network -> highway-env ``RoadNetwork`` (paper Section VI-A-2, the continuous AV world).

Mirrors highway-env's ``RoadNetwork`` (``highway_env/road/road.py``): :class:`SumoRoadNetwork`
subclasses it with the mapping back to SUMO ids, and :func:`build_road_network` fills it from
a sumolib net. Its lanes are :mod:`av_clpf.worlds.lane`'s; the road that vehicles drive on is
:mod:`av_clpf.worlds.road`.

How the net is lifted (every passenger lane of every edge, every connection through its ``via``
lanes):

* **Nodes and roads.** Each normal SUMO edge ``E`` that ``allows("passenger")`` becomes one
  highway-env road from node ``">E"`` (its start) to node ``"E>"`` (its end). Each SUMO
  connection between two such edges ``A -> B`` (passenger lanes on both sides) becomes part of
  the road ``"A>" -> ">B"``, one lane per (from lane, to lane) pair, whose centre line is the
  concatenation of the connection's internal ``via`` lane shapes. So ``shortest_path(">A",
  "B>")`` routes across junctions exactly as SUMO's connections allow.
* **Lane order.** highway-env's lane 0 is the leftmost, SUMO's lane 0 the rightmost: lane ``i``
  of a road of ``n`` lanes is SUMO lane ``n - 1 - i``. Connection lanes are ordered by their
  from-lane the same way (ties: by to-lane).
* **Axes.** SUMO's y axis points north, pygame's down: every coordinate is ``(x, -y)``, so a
  northbound lane heads up on screen and highway-env's lateral axis (to the right of travel on
  screen) matches the lane order above.
* **Narrow lanes.** Lanes narrower than :attr:`HighwayConfig.min_lane_width` (default 1 m; they
  break highway-env's lane logic) are dropped, with the connections that use them. A network
  without a drawable passenger lane raises :class:`~av_clpf.errors.InputError`.
* **Speed.** Lanes and the closest-lane index are :mod:`av_clpf.worlds.lane`'s.
  ``shortest_path`` is a BFS with a visited set (upstream enumerates simple paths, exponential
  on city networks), and ``position_heading_along_route`` clamps lane ids where a route narrows
  (upstream IndexError).
"""

from __future__ import annotations

import bisect
import time
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from highway_env.road.lane import LineType
from highway_env.road.road import LaneIndex, RoadNetwork, Route

from av_clpf.errors import InputError
from av_clpf.road.network import MAX_SIGNAL_PHASE, junction_link_indices, signal_plan, sumo_net
from av_clpf.worlds.lane import LaneGrid, SumoLane

PASSENGER = "passenger"
_NORMAL_FUNCTIONS = ("", "normal")


@dataclass(frozen=True)
class HighwayConfig:
    """How a SUMO network becomes a highway-env world, and how that world is simulated and drawn."""

    min_lane_width: float = 1.0
    """Lanes narrower than this are dropped (highway-env's lane logic breaks below ~1 m) [m]."""
    grid_cell: float = 25.0
    """Cell size of the lane spatial index [m]."""
    grid_margin: float = 4.0
    """A segment is indexed in every cell within this distance of it, so a query in one cell
    finds every lane within that distance [m]."""
    heading_weight: float = 4.0
    """Weight of the heading difference in closest-lane queries (as upstream's
    ``distance_with_heading``) [m/rad]."""
    simulation_frequency: int = 15
    """Simulation substeps per second, highway-env's default [Hz]."""
    screen_width: int = 600
    """Rendered frame width [px]."""
    screen_height: int = 600
    """Rendered frame height [px]."""
    scaling: float = 4.0
    """Zoom of the rendered frame [px/m]."""

    def __post_init__(self) -> None:
        if min(self.min_lane_width, self.grid_cell, self.scaling) <= 0 or self.grid_margin < 0:
            raise ValueError("min_lane_width, grid_cell, scaling must be positive, grid_margin >= 0")
        if self.simulation_frequency < 1 or min(self.screen_width, self.screen_height) < 16:
            raise ValueError("simulation_frequency >= 1 and a screen of at least 16 x 16 px")


def start_node(edge_id: str) -> str:
    """highway-env node at the start of a SUMO edge."""
    return f">{edge_id}"


def end_node(edge_id: str) -> str:
    """highway-env node at the end of a SUMO edge."""
    return f"{edge_id}>"


def edge_of_node(node: str) -> str:
    """The SUMO edge of a :func:`start_node` or :func:`end_node` name."""
    return node[1:] if node.startswith(">") else node[:-1]


def edge_of_lane(lane_index: LaneIndex) -> str:
    """The SUMO edge of an edge lane's highway-env index (road ``">E" -> "E>"``)."""
    return edge_of_node(lane_index[0])


@dataclass(frozen=True)
class Connection:
    """One SUMO connection lifted to a highway-env connection lane."""

    lane: LaneIndex
    """Its highway-env lane index."""
    from_lane: LaneIndex
    """The edge lane it leaves."""
    to_lane: LaneIndex
    """The edge lane it enters."""
    junction: str
    """SUMO junction id."""
    link_index: int
    """Index of the link in the junction's ``<request>`` table (-1 if unknown)."""
    state: str
    """SUMO link state letter (M, m, =, s, w, o, O; at a traffic light its default-state)."""
    direction: str
    """SUMO direction letter (s, l, r, L, R, t)."""
    tls: str
    """Traffic-light id, or ''."""
    tl_index: int
    """Link index in the traffic light's phase strings (-1 without one)."""


class SumoRoadNetwork(RoadNetwork):
    """highway-env's ``RoadNetwork`` of a SUMO net, with the mapping back to SUMO ids.

    Build it with :func:`build_road_network`. Besides ``graph``: ``edge_lanes[edge]`` (highway
    lane indices in SUMO lane order), ``sumo_lane_index[sumo lane id]``, ``connections``
    (per highway connection lane), ``next_lanes`` / ``prev_lanes`` (lane topology), the
    spatial index ``grid``, and per-junction regulation data for traffic.
    """

    def __init__(self, heading_weight: float = 4.0) -> None:
        super().__init__()
        self.heading_weight = heading_weight
        self.lanes: dict[LaneIndex, SumoLane] = {}
        self.edge_lanes: dict[str, tuple[LaneIndex, ...]] = {}
        self.sumo_lane_index: dict[str, LaneIndex] = {}
        self.connections: dict[LaneIndex, Connection] = {}
        self.connections_from: dict[LaneIndex, list[Connection]] = {}
        self.next_lanes: dict[LaneIndex, list[LaneIndex]] = {}
        self.prev_lanes: dict[LaneIndex, list[LaneIndex]] = {}
        self.junction_of_edge_end: dict[str, str] = {}
        self.tls_programs: dict[str, tuple[np.ndarray, tuple[str, ...]]] = {}
        """tls id -> (phase durations [s], phase state strings) of
        :func:`~av_clpf.road.network.signal_plan`, the plan every world runs."""
        self.foes: dict[str, dict[int, str]] = {}
        """junction id -> link index -> SUMO ``foes`` bit string (bit j: the links cross)."""
        self.prohibits: dict[str, dict[int, str]] = {}
        """junction id -> link index -> SUMO ``response`` bit string (bit j: yields to link j)."""
        self._signal_ends: dict[str, list[float]] = {}
        self.grid: LaneGrid | None = None
        self.grid_keys: list[LaneIndex] = []
        self._search: dict[LaneIndex, list[tuple[LaneIndex, SumoLane, float]]] = {}
        self.build_seconds = 0.0

    # -- queries --------------------------------------------------------------------------------
    def get_lane(self, index: LaneIndex) -> SumoLane:
        lane = self.lanes.get(index)
        if lane is not None:
            return lane
        _from, _to, _id = index
        lanes = self.graph[_from][_to]
        if _id is None:
            _id = 0
        return lanes[min(int(_id), len(lanes) - 1)]

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        """The closest lane via the spatial index (upstream scans every lane)."""
        hit = self.grid.closest(np.asarray(position, dtype=np.float64), heading, self.heading_weight)
        if hit is None:  # far from every lane: fall back on the full scan over the grid's segments
            d = np.hypot(*(self.grid.p0 - np.asarray(position)[None, :2]).T)
            hit = int(self.grid.owner[int(np.argmin(d))])
        return self.grid_keys[hit]

    def shortest_path(self, start: str, goal: str) -> list[str]:
        """Fewest-roads path of node names (BFS with a visited set; [] if none)."""
        if start == goal:
            return [start]
        parent = {start: None}
        queue = deque([start])
        while queue:
            node = queue.popleft()
            for nxt in sorted(self.graph.get(node, {})):
                if nxt in parent:
                    continue
                parent[nxt] = node
                if nxt == goal:
                    path = [nxt]
                    while parent[path[-1]] is not None:
                        path.append(parent[path[-1]])
                    return path[::-1]
                queue.append(nxt)
        return []

    def next_lane_given_next_road(
        self, _from: str, _to: str, _id: int, next_to: str, next_id: int | None, position: np.ndarray
    ) -> tuple[int, float]:
        """The route's lane if it names one (upstream overrides it whenever lane counts differ),
        else the SUMO successor of the current lane on that road, else the closest lane."""
        lanes = self.graph[_to][next_to]
        if next_id is None:
            succ = [k[2] for k in self.next_lanes.get((_from, _to, _id), []) if k[:2] == (_to, next_to)]
            if succ:
                next_id = succ[0]
            else:
                next_id = min(range(len(lanes)), key=lambda i: lanes[i].distance(position))
        next_id = min(int(next_id), len(lanes) - 1)
        return next_id, lanes[next_id].distance(position)

    def position_heading_along_route(
        self, route: Route, longitudinal: float, lateral: float, current_lane_index: LaneIndex
    ) -> tuple[np.ndarray, float]:
        """Upstream's, with lane ids clamped to the road's lane count (a route that narrows from
        three lanes to one raised IndexError upstream)."""
        route = [(a, b, None if i is None else min(int(i), len(self.graph[a][b]) - 1)) for a, b, i in route]
        cur = current_lane_index
        if cur is not None and cur[2] is not None:
            cur = (cur[0], cur[1], min(int(cur[2]), len(self.graph[cur[0]][cur[1]]) - 1))
        try:
            return super().position_heading_along_route(route, longitudinal, lateral, cur)
        except IndexError:
            a, b, _ = route[0]
            lane = self.get_lane((a, b, 0))
            return lane.position(longitudinal, lateral), lane.heading_at(longitudinal)

    def neighbour_search(self, lane_index: LaneIndex) -> list[tuple[LaneIndex, SumoLane, float]]:
        """(lane, geometry, longitudinal offset [m]) searched for neighbours of a vehicle on
        ``lane_index``: the lane, two lanes ahead along SUMO's topology, one behind (cached)."""
        found = self._search.get(lane_index)
        if found is None:
            lane = self.get_lane(lane_index)
            found = [(lane_index, lane, 0.0)]
            for nxt in self.next_lanes.get(lane_index, []):
                nl = self.get_lane(nxt)
                found.append((nxt, nl, lane.length))
                for nxt2 in self.next_lanes.get(nxt, []):
                    found.append((nxt2, self.get_lane(nxt2), lane.length + nl.length))
            for prev in self.prev_lanes.get(lane_index, []):
                pl = self.get_lane(prev)
                found.append((prev, pl, -pl.length))
            self._search[lane_index] = found
        return found

    def lanes_in_box(self, lo: np.ndarray, hi: np.ndarray) -> list[LaneIndex]:
        """Lane indices near an axis-aligned box of world coordinates (drawing, spawning)."""
        return [self.grid_keys[i] for i in self.grid.lanes_in_box(lo, hi)]

    def edge_lanes_in_box(self, lo: np.ndarray, hi: np.ndarray) -> tuple[list[LaneIndex], np.ndarray]:
        """The edge lanes (no junction's connection lanes) of :meth:`lanes_in_box`, in its order,
        and their lengths, float [n] [m] (spawning traffic)."""
        if getattr(self, "_grid_edge", None) is None:
            self._grid_edge = np.array([k not in self.connections for k in self.grid_keys], dtype=bool)
            self._grid_length = np.array([self.get_lane(k).length for k in self.grid_keys], dtype=np.float64)
        found = self.grid.lanes_in_box(lo, hi)
        found = found[self._grid_edge[found]]
        return [self.grid_keys[i] for i in found.tolist()], self._grid_length[found]

    def sumo_position(self, lane_index: LaneIndex, longitudinal: float) -> tuple[str, float]:
        """(SUMO edge id, position on the edge [m]) of a highway-env lane coordinate; on a
        connection lane it is the first internal edge (``:junction_k``)."""
        lane_id, pos = self.get_lane(lane_index).sumo_position(longitudinal)
        return lane_id[: lane_id.rfind("_")], pos

    def lane_of(self, sumo_lane_id: str) -> LaneIndex:
        """highway-env lane index of a SUMO lane id (normal edge lanes)."""
        return self.sumo_lane_index[sumo_lane_id]

    def edge_road(self, edge_id: str) -> tuple[str, str]:
        return start_node(edge_id), end_node(edge_id)

    def connection_road(self, from_edge: str, to_edge: str) -> tuple[str, str] | None:
        a, b = end_node(from_edge), start_node(to_edge)
        return (a, b) if b in self.graph.get(a, {}) else None

    def tls_state(self, tls: str, index: int, t: float) -> str:
        """Signal letter of a traffic-light link at simulated time ``t`` [s] (the signal plan,
        cycling from t = 0, :func:`~av_clpf.road.network.signal_letter`); 'O' when unknown."""
        plan = self.tls_programs.get(tls)
        if plan is None or index < 0:
            return "O"
        # signal_letter's lookup with the phase ends kept (it sums them at every call; a test
        # holds the two to the same letters)
        ends = self._signal_ends.get(tls)
        if ends is None:
            ends = self._signal_ends[tls] = np.cumsum(plan[0]).tolist()
        states = plan[1]
        i = min(bisect.bisect_right(ends, float(t) % ends[-1]), len(states) - 1)
        return states[i][index] if index < len(states[i]) else "O"


def _line_types(i: int, n: int) -> tuple[int, int]:
    left = LineType.CONTINUOUS_LINE if i == 0 else LineType.STRIPED
    right = LineType.CONTINUOUS_LINE if i == n - 1 else LineType.NONE
    return left, right


def _flip(shape) -> np.ndarray:
    pts = np.asarray(shape, dtype=np.float64)[:, :2].copy()
    pts[:, 1] *= -1.0
    return pts


def _via_chain(net, conn) -> tuple[list[str], np.ndarray, float, float, float]:
    """(via lane ids, concatenated flipped shape, SUMO length, width, speed limit [m/s]) of a
    connection; the limit is the lowest of its internal lanes' (SUMO's turning speed)."""
    ids: list[str] = []
    pts: list[np.ndarray] = []
    length = 0.0
    width = conn.getFromLane().getWidth()
    speed = float(conn.getToLane().getSpeed())
    via = conn.getViaLaneID()
    seen = set()
    while via and via not in seen:
        seen.add(via)
        try:
            lane = net.getLane(via)
        except KeyError:
            break
        ids.append(via)
        pts.append(_flip(lane.getShape()))
        length += lane.getLength()
        width = lane.getWidth()
        speed = min(speed, float(lane.getSpeed()))
        nxt = [c.getViaLaneID() or "" for c in lane.getOutgoing()]
        nxt_internal = [
            c.getToLane().getID() for c in lane.getOutgoing() if c.getToLane().getID().startswith(":")
        ]
        via = next((v for v in nxt if v.startswith(":")), "") or next(iter(nxt_internal), "")
    if not pts:  # a net without internal lanes: a straight hop from one lane's end to the next's start
        a = _flip(conn.getFromLane().getShape())[-1]
        b = _flip(conn.getToLane().getShape())[0]
        pts = [np.vstack([a, b])]
        length = 0.0  # read as the start of the next lane (sumo_position scales to 0)
        ids = [conn.getToLane().getID()]
    return ids, np.vstack(pts), length, width, speed


def _lane_ok(lane, min_width: float) -> bool:
    return lane.allows(PASSENGER) and lane.getWidth() >= min_width


def build_road_network(
    net,
    config: HighwayConfig | None = None,
    source: str = "network",
    max_signal_phase: float = MAX_SIGNAL_PHASE,
) -> SumoRoadNetwork:
    """Lift a sumolib net (read with internal edges and programs) to a :class:`SumoRoadNetwork`.

    Raises:
        InputError: if no passenger lane of the network can be drawn.
    """
    cfg = config or HighwayConfig()
    t0 = time.perf_counter()
    rn = SumoRoadNetwork(cfg.heading_weight)
    _add_edge_lanes(rn, net, cfg)
    if not rn.lanes:
        raise InputError(
            f"{source}: no drawable passenger lane (none allows passenger cars with width >= "
            f"{cfg.min_lane_width:g} m)"
        )
    _add_connection_lanes(rn, net, cfg)
    for tls in net.getTrafficLights():
        plan = signal_plan(net, tls.getID(), max_signal_phase)
        if plan is not None:
            rn.tls_programs[tls.getID()] = plan
    keys = list(rn.lanes)
    rn.grid = LaneGrid([(k, rn.lanes[k]) for k in keys], cfg.grid_cell, cfg.grid_margin)
    rn.grid_keys = keys
    rn.build_seconds = time.perf_counter() - t0
    return rn


def _add_edge_lanes(rn: SumoRoadNetwork, net, cfg: HighwayConfig) -> None:
    """Step 1: one road per passenger edge, its drawable lanes in highway-env order."""
    for edge in net.getEdges(withInternal=False):
        if edge.getFunction() not in _NORMAL_FUNCTIONS or not edge.allows(PASSENGER):
            continue
        kept = [ln for ln in edge.getLanes() if _lane_ok(ln, cfg.min_lane_width)]
        if not kept:
            continue
        a, b = start_node(edge.getID()), end_node(edge.getID())
        n = len(kept)
        ids = []
        for i, ln in enumerate(reversed(kept)):  # highway lane 0 = SUMO's leftmost
            lane = SumoLane(
                _flip(ln.getShape()),
                ln.getWidth(),
                ln.getSpeed(),
                _line_types(i, n),
                (ln.getID(),),
                ln.getLength(),
            )
            rn.add_lane(a, b, lane)
            key = (a, b, i)
            rn.lanes[key] = lane
            rn.sumo_lane_index[ln.getID()] = key
            ids.append(key)
        rn.edge_lanes[edge.getID()] = tuple(reversed(ids))  # SUMO lane order (rightmost first)
        rn.junction_of_edge_end[edge.getID()] = edge.getToNode().getID()


def _add_connection_lanes(rn: SumoRoadNetwork, net, cfg: HighwayConfig) -> None:
    """Step 2: one lane per passenger connection between drawn lanes, along its ``via`` lanes,
    with the junction's request tables; lanes of one connection road in from-lane order."""
    link_cache: dict[int, dict[int, int]] = {}
    by_road: dict[tuple[str, str], list[tuple[tuple[int, int], SumoLane, dict]]] = {}
    for edge_id in rn.edge_lanes:
        edge = net.getEdge(edge_id)
        for to_edge, conns in edge.getOutgoing().items():
            if to_edge.getID() not in rn.edge_lanes:
                continue
            for c in conns:
                fl, tl = c.getFromLane(), c.getToLane()
                if fl.getID() not in rn.sumo_lane_index or tl.getID() not in rn.sumo_lane_index:
                    continue
                if not c.allows(PASSENGER):
                    continue
                vias, pts, length, width, speed = _via_chain(net, c)
                node = c.getJunction()
                if id(node) not in link_cache:
                    link_cache[id(node)] = junction_link_indices(node)
                    rn.prohibits[node.getID()] = dict(getattr(node, "_prohibits", {}))
                    rn.foes[node.getID()] = dict(getattr(node, "_foes", {}))
                lane = SumoLane(
                    pts,
                    max(width, cfg.min_lane_width),
                    speed,
                    (LineType.NONE, LineType.NONE),
                    tuple(vias),
                    length,
                )
                road = (end_node(edge_id), start_node(to_edge.getID()))
                info = dict(
                    from_lane=rn.sumo_lane_index[fl.getID()],
                    to_lane=rn.sumo_lane_index[tl.getID()],
                    junction=node.getID(),
                    link_index=link_cache[id(node)].get(id(c), -1),
                    state=c.getState(),
                    direction=c.getDirection(),
                    tls=c.getTLSID() or "",
                    tl_index=int(c.getTLLinkIndex()) if c.getTLSID() else -1,
                )
                by_road.setdefault(road, []).append(((-fl.getIndex(), -tl.getIndex()), lane, info))
    for road, items in by_road.items():
        items.sort(key=lambda item: item[0])
        for i, (_, lane, info) in enumerate(items):
            rn.add_lane(*road, lane)
            key = (*road, i)
            rn.lanes[key] = lane
            conn = Connection(lane=key, **info)
            rn.connections[key] = conn
            rn.connections_from.setdefault(conn.from_lane, []).append(conn)
            rn.next_lanes.setdefault(conn.from_lane, []).append(key)
            rn.next_lanes.setdefault(key, []).append(conn.to_lane)
            rn.prev_lanes.setdefault(key, []).append(conn.from_lane)
            rn.prev_lanes.setdefault(conn.to_lane, []).append(key)
            for v in lane.sumo_lanes:
                rn.sumo_lane_index.setdefault(v, key)


@lru_cache(maxsize=4)
def network_for_file(
    network_file: str, config: HighwayConfig | None = None, max_signal_phase: float = MAX_SIGNAL_PHASE
) -> SumoRoadNetwork:
    """The highway-env network of a SUMO file, built once per process (read via
    :func:`av_clpf.road.network.sumo_net`)."""
    return build_road_network(sumo_net(network_file), config, str(Path(network_file)), max_signal_phase)


def routes_between(network: SumoRoadNetwork, from_edge: str, to_edge: str) -> list[str]:
    """Node path from the start of one SUMO edge to the end of another ([] if unreachable)."""
    return network.shortest_path(start_node(from_edge), end_node(to_edge))


__all__ = [
    "Connection",
    "HighwayConfig",
    "SumoRoadNetwork",
    "build_road_network",
    "edge_of_lane",
    "edge_of_node",
    "end_node",
    "network_for_file",
    "routes_between",
    "start_node",
]
