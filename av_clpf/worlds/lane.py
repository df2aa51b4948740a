"""highway-env lanes on SUMO geometry: :class:`SumoLane`, one SUMO lane's (or connection's) centre
line, and :class:`LaneGrid`, the spatial index of every lane segment of a network.

Mirrors highway-env's ``highway_env/road/lane.py`` (``AbstractLane``, ``PolyLane``), faster:

* :class:`SumoLane` keeps the polyline and computes local/global coordinates with numpy over its
  segments and a numba kernel (:func:`_project`; upstream ``PolyLane`` loops in Python).
* :class:`LaneGrid` is a uniform-grid spatial index of all lane segments, so
  ``get_closest_lane_index`` and "what is on screen" look only at nearby cells (upstream scans
  every lane).

Coordinates are highway-env's: SUMO's y already flipped (see :mod:`av_clpf.worlds.road_network`).
"""

from __future__ import annotations

import bisect
import math

import numba as nb
import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import LaneIndex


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
        """Indices of lanes with a segment near the axis-aligned box [lo, hi] [m], sorted (read
        only: the array is kept per range of cells, since spawning asks about the box around an
        ego that stays in the same cells for many decisions)."""
        c0, c1 = self._cell_of(lo[0], lo[1]), self._cell_of(hi[0], hi[1])
        cache = self.__dict__.setdefault("_boxes", {})
        out = cache.get((c0, c1))
        if out is None:
            found = [
                self.cell_lanes[(cx, cy)]
                for cx in range(c0[0], c1[0] + 1)
                for cy in range(c0[1], c1[1] + 1)
                if (cx, cy) in self.cell_lanes
            ]
            out = np.unique(np.concatenate(found)) if found else np.zeros(0, np.int64)
            out.flags.writeable = False
            if len(cache) >= BOX_CACHE:
                cache.clear()
            cache[c0, c1] = out
        return out


BOX_CACHE = 256
"""Ranges of cells whose lanes :meth:`LaneGrid.lanes_in_box` keeps [boxes]."""


__all__ = ["BOX_CACHE", "LaneGrid", "SumoLane"]
