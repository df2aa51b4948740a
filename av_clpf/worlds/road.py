"""The road that vehicles drive on: :class:`SumoRoad`, highway-env's ``Road`` on a
:class:`~av_clpf.worlds.road_network.SumoRoadNetwork`.

Mirrors highway-env's ``Road`` (``highway_env/road/road.py``), faster: neighbours are searched
over the SUMO lane topology (this lane, two lanes ahead, one behind) instead of every vehicle x
every lane, lane coordinates are computed once per position and lane, and a substep's collisions
are checked only for the pairs a numba broad-phase (:func:`_collision_candidates`) cannot rule
out (upstream tests every pair with polygons); the same collisions bit for bit.
"""

from __future__ import annotations

import time

import numba as nb
import numpy as np
from highway_env.road.road import LaneIndex, Road

from av_clpf.worlds.road_network import SumoRoadNetwork
from av_clpf.worlds.timing import WATCH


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
        ``vehicles`` (cached until the next step; set ``_by_lane = None`` after moving one).

        A vehicle changing lanes (``changing``, from ``change_from``) is on both lanes, as in
        SUMO's sublane model: the cars of the lane it moves into follow it from the start of the
        move. They used to see it only once lane tracking put it there, half-way over: the ego,
        coming over from a stop at the line, was struck from behind (test3, highway-env)."""
        groups = self._by_lane
        if groups is None:
            groups = self._by_lane = {}
            coordinates = self.coordinates
            for v in self.vehicles:
                if v.lane_index is not None:
                    key = tuple(v.lane_index)
                    keys: tuple = (key,)
                    if getattr(v, "changing", False):  # the lane it leaves and the one it moves to
                        for k in (v.change_from, tuple(v.target_lane_index)):
                            if k is not None and k not in keys:
                                keys += (k,)
                    for key in keys:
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
        if memo is not None and memo[0] is position:  # every move assigns a new position array
            out = memo[1].get(key)
            if out is not None:
                return out
            found = memo[1]
        else:
            found = {}
            vehicle._lane_coordinates = (position, found)
        out = found[key] = self.network.get_lane(key).local_coordinates(position)
        return out

    def to_lane_end(self, vehicle) -> float:
        """Distance from a vehicle's front to the end of its own lane [m]."""
        key = vehicle.lane_index
        return vehicle.lane.length - self.coordinates(vehicle, key)[0] - vehicle.LENGTH / 2

    def lanes_ahead(self, vehicle, count: int) -> list[LaneIndex]:
        """The next ``count`` lanes of the vehicle's route after the lane it is on ([] without a
        route, or off it).

        highway-env's ``follow_road`` pops a lane off the route once the vehicle's centre is
        within half a car of the lane's end, while lane tracking keeps the vehicle on that lane
        until its centre leaves it (hysteresis, :func:`~av_clpf.worlds.tracking.on_route_lane_update`):
        for those ~3 m the route already starts at the target lane, the next one. Looking the
        lane up in the route then failed and the leader search went blind at every lane end: an
        ego leaving a junction onto a short edge sped up for those metres toward a car standing
        just beyond, then found it 0.7 m away and struck it (3 of the 5 at-fault collisions of
        the best agent on test3, seed 1). A lane of the same road as the vehicle's (it is moving
        over to the lane its movement leaves from) counts as its lane."""
        route = vehicle.route
        if not route or vehicle.lane_index is None:
            return []
        key = tuple(vehicle.lane_index)
        try:
            at = route.index(key)  # route entries are lane-index tuples
        except ValueError:
            at = next((i for i, e in enumerate(route) if tuple(e[:2]) == key[:2]), None)
        if at is not None:
            return [tuple(e) for e in route[at + 1 : at + 1 + count]]
        target = getattr(vehicle, "target_lane_index", None)
        if target is not None and tuple(route[0][:2]) == tuple(target)[:2] != key[:2]:
            return [tuple(e) for e in route[:count]]  # popped: the route starts at the next lane
        return []

    def leader(self, vehicle) -> tuple[object | None, float | None]:
        """(nearest vehicle ahead, its centre distance along the lanes [m]) on the vehicle's own
        lane and the next two lanes of its route (:meth:`lanes_ahead`): the car it follows.
        Unlike :meth:`neighbours_with_distance`, lanes it will not take (a U-turn into the
        opposite edge, another connection) are not searched; a lane further on only when the
        nearer ones hold nobody ahead."""
        if vehicle.lane_index is None:
            return None, None
        net = self.network
        key = tuple(vehicle.lane_index)
        s = self.coordinates(vehicle, key)[0]
        groups = self.vehicles_by_lane()
        best, best_s = _ahead(groups.get(key, ()), vehicle, s, 0.0)
        if best is not None:
            return best, best_s - s
        offset = net.get_lane(key).length
        for entry in self.lanes_ahead(vehicle, 2):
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


__all__ = ["COLLISION_RANGE", "SEPARATION_MARGIN", "SumoRoad"]
