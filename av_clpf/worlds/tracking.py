"""Lane tracking: :func:`on_route_lane_update`, which lane a vehicle of the highway-env world is
on after each move.

Mirrors highway-env's ``Vehicle.on_state_update`` (``highway_env/vehicle/kinematics.py``),
which takes the network's closest lane every time: here the target lane is kept while the
vehicle is on it (hysteresis), the closest lane comes from the spatial index of
:class:`~av_clpf.worlds.lane.LaneGrid`, and entering a junction's connection lane is recorded.
"""

from __future__ import annotations


def on_route_lane_update(vehicle) -> None:
    """Lane tracking with hysteresis: keep the target lane while the vehicle is on it, else the
    spatial index's closest lane (vehicles' ``on_state_update``)."""
    road = vehicle.road
    if road is None:
        return
    net = road.network
    target = getattr(vehicle, "target_lane_index", None)
    lane_index = lane = None
    if target is not None:
        lane = net.get_lane(target)
        lon, lat = road.coordinates(vehicle, target)
        if abs(lat) <= lane.width / 2 + 0.5 and -0.5 <= lon <= lane.length + 0.5:
            lane_index = tuple(target)
    if lane_index is None:
        lane_index = net.get_closest_lane_index(vehicle.position, vehicle.heading)
        lane = net.get_lane(lane_index)
    conn = net.connections.get(tuple(lane_index))
    if conn is not None:
        where = getattr(vehicle, "entered_junction", None)
        if where is None or where[0] != conn.junction:
            vehicle.entered_junction = (conn.junction, float(getattr(road, "time", 0.0)))
    vehicle.lane_index = lane_index
    vehicle.lane = lane


__all__ = ["on_route_lane_update"]
