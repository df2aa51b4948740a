"""Kinematics with the controller: :class:`FastKinematics`, the mixin that moves and steers the
ego and the traffic cars of the highway-env world.

Mirrors highway-env's ``Vehicle.step`` (the kinematic bicycle model,
``highway_env/vehicle/kinematics.py``) and ``ControlledVehicle.steering_control`` /
``follow_road`` (``highway_env/vehicle/controller.py``): the bicycle model in scalar math, with a
car's wheelbase (:data:`WHEELBASE`), steered by pure pursuit instead of upstream's cascaded
lateral controller.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.road import LaneIndex

PURSUIT_TIME = 0.5
"""Lookahead time of the pure-pursuit lateral controller along the lane [s]."""
PURSUIT_MIN = 3.0
"""Shortest lookahead distance of the lateral controller [m]."""
TAU = 2 * math.pi
"""A full turn [rad]."""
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
    changing = False
    """A lane change is under way: :attr:`change_speed` applies."""
    change_speed: float | None = None
    """If set, the car changes lanes at about this lateral speed: pure pursuit
    looks at least ``|lateral offset| / tan(angle)`` ahead, angle = ``asin(change_speed /
    speed)`` up to :attr:`change_angle` [m/s]."""
    change_angle = math.pi / 2
    """Largest angle off the target lane's direction :attr:`change_speed` steers at (the ego's is
    ``EgoConfig.lane_change_angle``) [rad]."""

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """Pure pursuit of the lane centre :data:`PURSUIT_TIME` ahead (at least
        :data:`PURSUIT_MIN` m, and the distance :attr:`change_speed` asks for), converted to a
        bicycle-model steering angle."""
        lane = self.road.network.get_lane(target_lane_index)
        lon, lat = self.road.coordinates(self, target_lane_index)
        return self._pursuit(lane, lon, lat)

    def follow_and_steer(self) -> float:
        """:meth:`follow_road`, then :meth:`steering_control` of the target lane, looking the lane
        and the vehicle's coordinate on it up once (twice when the target changes)."""
        road = self.road
        net = road.network
        target = self.target_lane_index
        lane = net.get_lane(target)
        lon, lat = road.coordinates(self, target)
        if lon > lane.length - lane.VEHICLE_LENGTH / 2:
            target = self.target_lane_index = net.next_lane(
                target, route=self.route, position=self.position, np_random=road.np_random
            )
            lane = net.get_lane(target)
            lon, lat = road.coordinates(self, target)
        return self._pursuit(lane, lon, lat)

    def _pursuit(self, lane, lon: float, lat: float = 0.0) -> float:
        """The pure-pursuit steering angle toward ``lane``'s centre from coordinate ``lon``,
        ``lat`` [rad] (the clamps are ``max``/``min`` spelled out: the first argument on a tie)."""
        lookahead = self.speed * self.pursuit_time
        lookahead = lookahead if lookahead > self.pursuit_min else self.pursuit_min
        if self.changing and self.change_speed is not None and lat != 0.0:
            sine = self.change_speed / self.speed if self.speed > 0.0 else 1.0
            angle = math.asin(sine) if sine < 1.0 else math.pi / 2
            angle = angle if angle < self.change_angle else self.change_angle
            wide = abs(lat) / math.tan(angle)
            lookahead = wide if wide > lookahead else lookahead
        tx, ty = lane.position_xy(lon + lookahead, 0.0)
        px, py = self.position.tolist()
        dx, dy = tx - px, ty - py
        dist = math.hypot(dx, dy)
        if 1e-6 > dist:
            dist = 1e-6
        alpha = (math.atan2(dy, dx) - self.heading + math.pi) % TAU - math.pi
        ratio = self.wheelbase * math.sin(alpha) / dist
        ratio = ratio if ratio < 1.0 else 1.0
        steer = math.atan(2 * math.tan(math.asin(ratio if ratio > -1.0 else -1.0)))
        bound = self.MAX_STEERING_ANGLE
        steer = steer if steer < bound else bound
        return steer if steer > -bound else -bound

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
        speed = self.speed + acc * dt
        self.speed = 0.0 if 0.0 > speed else speed  # max(speed, 0.0)
        self.on_state_update()


__all__ = ["PURSUIT_MIN", "PURSUIT_TIME", "WHEELBASE", "FastKinematics"]
