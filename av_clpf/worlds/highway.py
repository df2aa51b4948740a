"""SUMO network -> highway-env ``RoadNetwork`` (paper Section VI-A-2, the continuous AV world).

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
* **Speed.** :class:`SumoLane` keeps the polyline and computes local/global coordinates with
  numpy over its segments (upstream ``PolyLane`` loops in Python); :class:`LaneGrid` is a
  uniform-grid spatial index of all lane segments, so ``get_closest_lane_index`` and "what is on
  screen" look only at nearby cells (upstream scans every lane). ``shortest_path`` is a BFS with
  a visited set (upstream enumerates simple paths, exponential on city networks), and
  ``position_heading_along_route`` clamps lane ids where a route narrows (upstream IndexError).
"""

from __future__ import annotations

import bisect
import math
import time
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numba as nb
import numpy as np
from highway_env.road.lane import AbstractLane, LineType
from highway_env.road.road import LaneIndex, Road, RoadNetwork, Route

from av_clpf.errors import InputError
from av_clpf.road.network import MAX_SIGNAL_PHASE, junction_link_indices, signal_plan, sumo_net
from av_clpf.worlds.timing import WATCH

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


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    return (angle + np.pi) % (2 * np.pi) - np.pi


@nb.njit(cache=True)
def _project(px, py, geometry):  # pragma: no cover (compiled)
    """(longitudinal, lateral) of the point (px, py) on a polyline, ``geometry`` [n, 6]: per
    segment its start (x, y), unit direction (x, y), length and start coordinate. The closest
    point over all segments (the first on a tie), extrapolated before the start and past the end.

    The operations of numpy's ``clip``/``argmin`` over the segments, in the same order (no
    ``fastmath``), so the result is the same bit for bit; one call costs about a microsecond
    instead of 15.
    """
    n = geometry.shape[0]
    best = 0
    best_d = np.inf
    best_proj = best_t = best_dx = best_dy = 0.0
    for i in range(n):
        dx = px - geometry[i, 0]
        dy = py - geometry[i, 1]
        proj = dx * geometry[i, 2] + dy * geometry[i, 3]
        t = proj if proj > 0.0 else 0.0
        t = t if t < geometry[i, 4] else geometry[i, 4]
        cx = dx - t * geometry[i, 2]
        cy = dy - t * geometry[i, 3]
        d = cx * cx + cy * cy
        if d < best_d or i == 0:
            best, best_d, best_proj, best_t, best_dx, best_dy = i, d, proj, t, dx, dy
    if (best == 0 and best_proj < 0) or (best == n - 1 and best_proj > geometry[best, 4]):
        lon = geometry[best, 5] + best_proj  # before the start / past the end: extrapolate
    else:
        lon = geometry[best, 5] + best_t
    lat = best_dy * geometry[best, 2] - best_dx * geometry[best, 3]
    return lon, lat


class SumoLane(AbstractLane):
    """A fixed-width polyline lane with vectorized local/global coordinates.

    Args:
        points: Centre line in highway-env coordinates (already y-flipped), [n, 2] [m].
        width: Lane width [m].
        speed_limit: SUMO speed limit [m/s].
        line_types: highway-env line types (left, right).
        sumo_lanes: SUMO lane ids along the lane (one for an edge lane; the via lanes of a
            connection).
        sumo_length: SUMO's length of the lane (``lane.getLength()``, may differ from the
            shape's) [m]; used to convert longitudinal coordinates to SUMO lane positions.
    """

    def __init__(
        self,
        points: np.ndarray,
        width: float,
        speed_limit: float,
        line_types: tuple[int, int],
        sumo_lanes: tuple[str, ...],
        sumo_length: float,
    ) -> None:
        pts = np.asarray(points, dtype=np.float64)[:, :2]
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-6])
        pts = pts[keep]
        if len(pts) < 2:  # a zero-length internal lane: give it a stub so headings exist
            pts = np.vstack([pts[:1], pts[:1] + [0.05, 0.0]])
        d = np.diff(pts, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        self.points = pts
        self.p0 = pts[:-1]
        self.u = d / seg[:, None]
        self.seg_length = seg
        self.s0 = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
        self._s0 = self.s0.tolist()
        self.headings = np.arctan2(self.u[:, 1], self.u[:, 0])
        self._headings = self.headings.tolist()
        self.length = float(seg.sum())
        self.width = float(width)
        self.speed_limit = float(speed_limit)
        self.line_types = list(line_types)
        self.forbidden = False
        self.priority = 0
        self.sumo_lanes = tuple(sumo_lanes)
        self.sumo_length = float(sumo_length)
        self._single = len(seg) == 1
        self._geometry = np.ascontiguousarray(np.column_stack([self.p0, self.u, seg, self.s0]))
        self._p0 = [(float(x), float(y)) for x, y in self.p0]
        self._u = [(float(x), float(y)) for x, y in self.u]
        self._u0 = self._u[0]
        self._p00 = self._p0[0]

    def _segment(self, longitudinal: float) -> int:
        i = bisect.bisect_right(self._s0, float(longitudinal)) - 1  # at most the last segment
        return i if i > 0 else 0

    def position(self, longitudinal: float, lateral: float) -> np.ndarray:
        return np.array(self.position_xy(longitudinal, lateral), dtype=np.float64)

    def position_xy(self, longitudinal: float, lateral: float = 0.0) -> tuple[float, float]:
        """:meth:`position` as two floats (no array) [m]."""
        i = self._segment(longitudinal)
        ux, uy = self._u[i]
        x0, y0 = self._p0[i]
        ds = float(longitudinal) - self._s0[i]
        return x0 + ux * ds - uy * lateral, y0 + uy * ds + ux * lateral

    def positions(self, longitudinal: np.ndarray, lateral: float | np.ndarray = 0.0) -> np.ndarray:
        """World positions of many longitudinal coordinates at once, [n, 2] [m]."""
        s = np.asarray(longitudinal, dtype=np.float64)
        i = np.clip(np.searchsorted(self.s0, s, side="right") - 1, 0, len(self.s0) - 1)
        u = self.u[i]
        ds = (s - self.s0[i])[:, None]
        normal = np.stack([-u[:, 1], u[:, 0]], axis=1)
        return self.p0[i] + u * ds + normal * np.asarray(lateral, dtype=np.float64).reshape(-1, 1)

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        px, py = float(position[0]), float(position[1])
        if self._single:
            ux, uy = self._u0
            dx, dy = px - self._p00[0], py - self._p00[1]
            return dx * ux + dy * uy, dy * ux - dx * uy
        return _project(px, py, self._geometry)

    def heading_at(self, longitudinal: float) -> float:
        return self._headings[self._segment(longitudinal)]

    def width_at(self, longitudinal: float) -> float:
        return self.width

    def sumo_position(self, longitudinal: float) -> tuple[str, float]:
        """(SUMO lane id, lane position [m]) of a longitudinal coordinate (first via lane of a
        connection: a junction position counts as on the junction)."""
        scale = self.sumo_length / self.length if self.length > 0 else 1.0
        return self.sumo_lanes[0], float(min(max(longitudinal, 0.0), self.length) * scale)

    @classmethod
    def from_config(cls, config: dict) -> SumoLane:
        return cls(**config)

    def to_config(self) -> dict:
        return {
            "class_path": f"{type(self).__module__}.{type(self).__name__}",
            "config": {
                "points": self.points.tolist(),
                "width": self.width,
                "speed_limit": self.speed_limit,
                "line_types": list(self.line_types),
                "sumo_lanes": list(self.sumo_lanes),
                "sumo_length": self.sumo_length,
            },
        }


@nb.njit(cache=True)
def _closest_segment(px, py, heading, use_heading, heading_weight, geometry, segs):  # pragma: no cover
    """Position in ``segs`` of the segment nearest (px, py): distance plus ``heading_weight``
    times the wrapped heading difference (with ``use_heading``); the first on a tie. numpy's
    clip / hypot / argmin over the segments in the same operations (hypot is libm's in both)."""
    best = 0
    best_cost = np.inf
    for k in range(segs.shape[0]):
        g = geometry[segs[k]]
        dx = px - g[0]
        dy = py - g[1]
        proj = dx * g[2] + dy * g[3]
        t = proj if proj > 0.0 else 0.0
        t = t if t < g[4] else g[4]
        cost = math.hypot(dx - g[2] * t, dy - g[3] * t)
        if use_heading:
            cost = cost + heading_weight * abs((heading - g[5] + np.pi) % (2 * np.pi) - np.pi)
        if cost < best_cost or k == 0:
            best, best_cost = k, cost
    return best


class LaneGrid:
    """Uniform-grid spatial index of lane segments (closest-lane and on-screen queries).

    Each cell holds the segments within ``margin`` of it as flat arrays, so a query is a few
    vectorized operations over one cell's segments.
    """

    def __init__(self, lanes: list[tuple[LaneIndex, SumoLane]], cell: float, margin: float) -> None:
        self.cell = float(cell)
        self.keys = [k for k, _ in lanes]
        buckets: dict[tuple[int, int], list[tuple[int, int]]] = {}
        p0s, us, lens, heads = [], [], [], []
        owner = []
        for li, (_, lane) in enumerate(lanes):
            for j in range(len(lane.seg_length)):
                a = lane.p0[j]
                b = a + lane.u[j] * lane.seg_length[j]
                lo = np.minimum(a, b) - margin
                hi = np.maximum(a, b) + margin
                sid = len(owner)
                owner.append(li)
                p0s.append(a)
                us.append(lane.u[j])
                lens.append(lane.seg_length[j])
                heads.append(lane.headings[j])
                for cx in range(int(math.floor(lo[0] / cell)), int(math.floor(hi[0] / cell)) + 1):
                    for cy in range(int(math.floor(lo[1] / cell)), int(math.floor(hi[1] / cell)) + 1):
                        buckets.setdefault((cx, cy), []).append((sid, li))
        self.p0 = np.asarray(p0s).reshape(-1, 2)
        self.u = np.asarray(us).reshape(-1, 2)
        self.seg_length = np.asarray(lens)
        self.heading = np.asarray(heads)
        self.geometry = np.ascontiguousarray(
            np.column_stack([self.p0, self.u, self.seg_length, self.heading]).reshape(-1, 6)
        )
        """Per segment: start (x, y), unit direction (x, y), length, heading (the kernels' layout)."""
        self.owner = np.asarray(owner, dtype=np.int64)
        self.cells: dict[tuple[int, int], np.ndarray] = {
            k: np.array(sorted({s for s, _ in v}), dtype=np.int64) for k, v in buckets.items()
        }
        self.cell_lanes: dict[tuple[int, int], np.ndarray] = {
            k: np.array(sorted({li for _, li in v}), dtype=np.int64) for k, v in buckets.items()
        }

    def _cell_of(self, x: float, y: float) -> tuple[int, int]:
        return int(math.floor(x / self.cell)), int(math.floor(y / self.cell))

    def closest(self, position: np.ndarray, heading: float | None, heading_weight: float) -> int | None:
        """Index (into ``keys``) of the lane closest to a position (with heading), or None."""
        x, y = float(position[0]), float(position[1])
        segs = self.cells.get(self._cell_of(x, y))
        if segs is None or len(segs) == 0:
            return None
        h = 0.0 if heading is None else float(heading)
        best = _closest_segment(x, y, h, heading is not None, float(heading_weight), self.geometry, segs)
        return int(self.owner[segs[best]])

    def lanes_in_box(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices of lanes with a segment near the axis-aligned box [lo, hi] [m]."""
        c0, c1 = self._cell_of(lo[0], lo[1]), self._cell_of(hi[0], hi[1])
        found = [
            self.cell_lanes[(cx, cy)]
            for cx in range(c0[0], c1[0] + 1)
            for cy in range(c0[1], c1[1] + 1)
            if (cx, cy) in self.cell_lanes
        ]
        return np.unique(np.concatenate(found)) if found else np.zeros(0, np.int64)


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


def _ahead(group, vehicle, s: float, offset: float) -> tuple[object | None, float | None]:
    """The nearest of ``group`` [(vehicle, longitudinal [m])] at or ahead of ``s`` once ``offset``
    is added (not ``vehicle`` itself; the first on a tie), and its shifted coordinate [m]."""
    best, best_s = None, None
    for v, s_v in group:
        if v is vehicle:
            continue
        s_v += offset
        if s_v >= s and (best_s is None or s_v < best_s):
            best, best_s = v, s_v
    return best, best_s


class SumoRoad(Road):
    """highway-env's ``Road`` on a :class:`SumoRoadNetwork`: neighbour search over the lane
    topology (this lane, two lanes ahead, one behind) instead of every vehicle x every lane."""

    network: SumoRoadNetwork

    def __init__(self, network: SumoRoadNetwork, np_random: np.random.Generator, **kwargs) -> None:
        super().__init__(network=network, vehicles=[], np_random=np_random, **kwargs)
        self._by_lane: dict[LaneIndex, list] | None = None
        self.time = 0.0
        """Simulated time [s] (traffic-light phases)."""
        self.collisions: list[tuple] = []
        """Pairs of vehicles in each collision so far, in order."""

    def vehicles_by_lane(self) -> dict[LaneIndex, list[tuple[object, float]]]:
        """lane index -> [(vehicle on it, its longitudinal coordinate there [m])], in the order of
        ``vehicles`` (cached until the next step; set ``_by_lane = None`` after moving one)."""
        groups = self._by_lane
        if groups is None:
            groups = self._by_lane = {}
            coordinates = self.coordinates
            for v in self.vehicles:
                if v.lane_index is not None:
                    key = tuple(v.lane_index)
                    group = groups.get(key)
                    if group is None:
                        group = groups[key] = []
                    group.append((v, coordinates(v, key)[0]))
        return groups

    def coordinates(self, vehicle, key: LaneIndex | None = None) -> tuple[float, float]:
        """(longitudinal, lateral) of a vehicle's position on lane ``key`` (default: its own) [m],
        computed once per position and lane: a substep asks for the same ones many times (lane
        tracking, following the road, steering, the leader search, right of way)."""
        if key is None:
            key = vehicle.lane_index
        if type(key) is not tuple:
            key = tuple(key)
        position = vehicle.position
        memo = getattr(vehicle, "_lane_coordinates", None)
        if memo is None or memo[0] is not position:  # every move assigns a new position array
            memo = vehicle._lane_coordinates = (position, {})
        found = memo[1]
        out = found.get(key)
        if out is None:
            out = found[key] = self.network.get_lane(key).local_coordinates(position)
        return out

    def to_lane_end(self, vehicle) -> float:
        """Distance from a vehicle's front to the end of its own lane [m]."""
        key = tuple(vehicle.lane_index)
        return self.network.get_lane(key).length - self.coordinates(vehicle, key)[0] - vehicle.LENGTH / 2

    def leader(self, vehicle) -> tuple[object | None, float | None]:
        """(nearest vehicle ahead, its centre distance along the lanes [m]) on the vehicle's own
        lane and the next two lanes of its route: the car it follows. Unlike
        :meth:`neighbours_with_distance`, lanes it will not take (a U-turn into the opposite
        edge, another connection) are not searched; a lane further on only when the nearer
        ones hold nobody ahead."""
        if vehicle.lane_index is None:
            return None, None
        net = self.network
        key = tuple(vehicle.lane_index)
        s = self.coordinates(vehicle, key)[0]
        groups = self.vehicles_by_lane()
        best, best_s = _ahead(groups.get(key, ()), vehicle, s, 0.0)
        if best is not None:
            return best, best_s - s
        route = vehicle.route
        if not route:
            return None, None
        try:
            at = route.index(key)  # route entries are lane-index tuples
        except ValueError:
            return None, None
        offset = net.get_lane(key).length
        for entry in route[at + 1 : at + 3]:
            entry = tuple(entry)
            best, best_s = _ahead(groups.get(entry, ()), vehicle, s, offset)
            if best is not None:
                return best, best_s - s
            offset += net.get_lane(entry).length
        return None, None

    def neighbour_vehicles(self, vehicle, lane_index: LaneIndex | None = None):
        front, _, rear, _ = self.neighbours_with_distance(vehicle, lane_index)
        return front, rear

    def neighbours_with_distance(self, vehicle, lane_index: LaneIndex | None = None):
        """(front vehicle, its distance along the lanes [m], rear vehicle, its distance [m])."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None, None, None
        lane_index = tuple(lane_index)
        net = self.network
        s = self.coordinates(vehicle, lane_index)[0]
        groups = self.vehicles_by_lane()
        s_front = s_rear = None
        v_front = v_rear = None
        seen = set()
        for key, _, offset in net.neighbour_search(lane_index):
            group = groups.get(key)
            if not group:
                continue
            for v, s_v in group:
                if v is vehicle or id(v) in seen:
                    continue
                seen.add(id(v))
                s_v += offset
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front, v_front = s_v, v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear, v_rear = s_v, v
        return (
            v_front,
            None if s_front is None else s_front - s,
            v_rear,
            None if s_rear is None else s - s_rear,
        )

    def step(self, dt: float) -> None:
        """Upstream's step, with collisions checked only between vehicles closer than
        :data:`COLLISION_RANGE` (upstream tests every pair with polygons) whose rectangles can
        meet within the step (:func:`_collision_candidates`); each new collision's pair of
        vehicles is appended to ``collisions``."""
        t = time.perf_counter()
        vehicles = self.vehicles
        flat: list[float] = []
        for v in vehicles:
            v.step(dt)
            flat += v.position.tolist()
            flat += (v.heading, v.speed, v.LENGTH, v.WIDTH, v.diagonal)
        t = WATCH.add("motion", t)
        if len(vehicles) > 1:
            body = np.array(flat, dtype=np.float64).reshape(len(vehicles), 7)
            pairs = _collision_candidates(body, float(dt), COLLISION_RANGE, SEPARATION_MARGIN)
            for i, j in pairs.tolist():
                a, b = vehicles[i], vehicles[j]
                before = (a.crashed, b.crashed, a.impact is None, b.impact is None)
                a.handle_collisions(b, dt)
                if (a.crashed, b.crashed, a.impact is None, b.impact is None) != before:
                    self.collisions.append((a, b))
        for v in vehicles:
            for other in self.objects:
                v.handle_collisions(other, dt)
        self.time += dt
        self._by_lane = None
        WATCH.add("collisions", t)


COLLISION_RANGE = 12.0
"""Vehicles farther apart than this cannot touch within one substep [m]."""
SEPARATION_MARGIN = 1e-6
"""A pair is left out of highway-env's collision check only if its rectangles stay apart by more
than this, far above the rounding of the two computations [m]."""


@nb.njit(cache=True)
def _collision_candidates(body, dt, reach, margin):  # pragma: no cover (compiled)
    """Pairs (i, j), i < j in row-major order, that highway-env's ``handle_collisions(i, j)``
    could find touching within ``dt``; ``body`` [n, 7] is x, y, heading, speed, length, width,
    diagonal per vehicle.

    A pair is left out when its centres are ``reach`` or more apart, when they are farther than
    highway-env's own spherical pre-check allows (``(diagonal_i + diagonal_j) / 2 + speed_i
    dt``), or when one of the four rectangle axes separates the two bodies with i swept along
    its displacement relative to j: then highway-env's separating-axis test reports neither
    "intersecting" nor "will intersect" and does nothing. ``margin`` keeps every pair that the
    rounding of highway-env's own arithmetic could decide otherwise.
    """
    n = body.shape[0]
    out = []
    for i in range(n):
        xi, yi, hi, vi, li, wi, di = (
            body[i, 0],
            body[i, 1],
            body[i, 2],
            body[i, 3],
            body[i, 4],
            body[i, 5],
            body[i, 6],
        )
        ci, si = np.cos(hi), np.sin(hi)
        for j in range(i + 1, n):
            dx = body[j, 0] - xi
            dy = body[j, 1] - yi
            d2 = dx * dx + dy * dy
            if not d2 < reach * reach:
                continue
            if np.sqrt(d2) > 0.5 * (di + body[j, 6]) + vi * dt + margin:
                continue
            cj, sj = np.cos(body[j, 2]), np.sin(body[j, 2])
            # displacement of i relative to j over the step
            rx = vi * dt * ci - body[j, 3] * dt * cj
            ry = vi * dt * si - body[j, 3] * dt * sj
            apart = False
            for k in range(4):
                if k == 0:
                    ax, ay = ci, si
                elif k == 1:
                    ax, ay = -si, ci
                elif k == 2:
                    ax, ay = cj, sj
                else:
                    ax, ay = -sj, cj
                ri = 0.5 * li * abs(ci * ax + si * ay) + 0.5 * wi * abs(-si * ax + ci * ay)
                rj = 0.5 * body[j, 4] * abs(cj * ax + sj * ay) + 0.5 * body[j, 5] * abs(-sj * ax + cj * ay)
                centre = dx * ax + dy * ay  # j's centre relative to i's, along the axis
                sweep = rx * ax + ry * ay
                lo_i, hi_i = -ri + min(sweep, 0.0), ri + max(sweep, 0.0)
                if max(centre - rj - hi_i, lo_i - (centre + rj)) > margin:
                    apart = True
                    break
            if not apart:
                out.append((i, j))
    result = np.empty((len(out), 2), dtype=np.int64)
    for k in range(len(out)):
        result[k, 0], result[k, 1] = out[k]
    return result


PURSUIT_TIME = 0.5
"""Lookahead time of the pure-pursuit lateral controller along the lane [s]."""
PURSUIT_MIN = 3.0
"""Shortest lookahead distance of the lateral controller [m]."""
WHEELBASE = 2.7
"""Axle distance of the kinematic bicycle model, a mid-size passenger car's [m]. Upstream uses
the body length (5 m): in SUMO's tight junction corners (radius ~5 m) such a car's body turns
30 degrees off the path and its corner sweeps over the lane edge into the oncoming lane, where
it struck cars waiting at their stop line (5 of 100 highway-env episodes of the best agent on
test1 ended in an ego-at-fault collision with 5 m, none with 2.7 m)."""


class FastKinematics:
    """Mixin: highway-env's kinematic bicycle model in scalar math (upstream's numpy-on-scalars
    dominates the simulation time on city networks), steered by pure pursuit: upstream's
    cascaded lateral controller (0.1 s lookahead) lags in SUMO's tight junction curves at urban
    speeds and swings into the oncoming lane."""

    pursuit_time = PURSUIT_TIME
    pursuit_min = PURSUIT_MIN
    wheelbase = WHEELBASE

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """Pure pursuit of the lane centre :data:`PURSUIT_TIME` ahead (at least
        :data:`PURSUIT_MIN` m), converted to a bicycle-model steering angle."""
        lane = self.road.network.get_lane(target_lane_index)
        lon, _ = self.road.coordinates(self, target_lane_index)
        lookahead = max(self.pursuit_min, self.speed * self.pursuit_time)
        tx, ty = lane.position_xy(lon + lookahead, 0.0)
        px, py = self.position.tolist()
        dx, dy = tx - px, ty - py
        dist = max(math.hypot(dx, dy), 1e-6)
        alpha = (math.atan2(dy, dx) - self.heading + math.pi) % (2 * math.pi) - math.pi
        beta = math.asin(max(-1.0, min(1.0, self.wheelbase * math.sin(alpha) / dist)))
        steer = math.atan(2 * math.tan(beta))
        return max(-self.MAX_STEERING_ANGLE, min(self.MAX_STEERING_ANGLE, steer))

    def follow_road(self) -> None:
        """Upstream's: at the end of the target lane (``AbstractLane.after_end``), switch to the next."""
        net = self.road.network
        lane = net.get_lane(self.target_lane_index)
        if self.road.coordinates(self, self.target_lane_index)[0] > lane.length - lane.VEHICLE_LENGTH / 2:
            self.target_lane_index = net.next_lane(
                self.target_lane_index,
                route=self.route,
                position=self.position,
                np_random=self.road.np_random,
            )

    def step(self, dt: float) -> None:
        if self.crashed:
            self.action["steering"] = 0.0
            self.action["acceleration"] = -1.0 * self.speed
        delta_f = float(self.action["steering"])
        acc = float(self.action["acceleration"])
        beta = math.atan(0.5 * math.tan(delta_f))
        h = self.heading + beta
        ds = self.speed * dt
        x, y = self.position.tolist()
        self.position = np.array([x + ds * math.cos(h), y + ds * math.sin(h)])
        if self.impact is not None:
            self.position = self.position + self.impact
            self.crashed = True
            self.impact = None
        self.heading += self.speed * math.sin(beta) / (self.wheelbase / 2) * dt
        # braking never reverses (upstream lets a car brake past 0 into reverse, MIN_SPEED = -40)
        self.speed = max(self.speed + acc * dt, 0.0)
        self.on_state_update()


def on_route_lane_update(vehicle) -> None:
    """Lane tracking with hysteresis: keep the target lane while the vehicle is on it, else the
    spatial index's closest lane (vehicles' ``on_state_update``)."""
    road = vehicle.road
    if road is None:
        return
    net = road.network
    target = getattr(vehicle, "target_lane_index", None)
    lane_index = None
    if target is not None:
        lane = net.get_lane(target)
        lon, lat = road.coordinates(vehicle, target)
        if abs(lat) <= lane.width / 2 + 0.5 and -0.5 <= lon <= lane.length + 0.5:
            lane_index = tuple(target)
    if lane_index is None:
        lane_index = net.get_closest_lane_index(vehicle.position, vehicle.heading)
    conn = net.connections.get(tuple(lane_index))
    if conn is not None:
        where = getattr(vehicle, "entered_junction", None)
        if where is None or where[0] != conn.junction:
            vehicle.entered_junction = (conn.junction, float(getattr(road, "time", 0.0)))
    vehicle.lane_index = lane_index
    vehicle.lane = net.get_lane(lane_index)


def routes_between(network: SumoRoadNetwork, from_edge: str, to_edge: str) -> list[str]:
    """Node path from the start of one SUMO edge to the end of another ([] if unreachable)."""
    return network.shortest_path(start_node(from_edge), end_node(to_edge))


__all__ = [
    "Connection",
    "HighwayConfig",
    "LaneGrid",
    "FastKinematics",
    "WHEELBASE",
    "SumoLane",
    "SumoRoad",
    "SumoRoadNetwork",
    "build_road_network",
    "edge_of_lane",
    "edge_of_node",
    "end_node",
    "network_for_file",
    "on_route_lane_update",
    "routes_between",
    "start_node",
]
