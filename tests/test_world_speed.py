"""The shortcuts that keep the continuous worlds at simulation speed compute what they replace."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from av_clpf.road import load_environment
from av_clpf.scenarios import scenarios_root
from av_clpf.worlds.grounding import Grounding, sumo_net
from av_clpf.worlds.road_network import build_road_network
from av_clpf.worlds.sumo_loop import SumoLoopConfig, SumoWorld

SCENARIOS = scenarios_root() / "av"


def test_edge_lanes_in_box_are_the_filtered_lanes_in_box_and_their_lengths():
    """The cached boxes and the per-lane arrays give spawning the lanes (in order) and lengths
    (bit for bit) of filtering :meth:`lanes_in_box` by hand, on repeated and new boxes."""
    rn = build_road_network(sumo_net(str(SCENARIOS / "test3.net.xml.gz")))
    rng = np.random.default_rng(5)
    lo, hi = rn.grid.p0.min(axis=0), rn.grid.p0.max(axis=0)
    centres = [rng.uniform(lo, hi) for _ in range(60)]
    checked = 0
    for centre in centres + centres[:20]:  # the second visit hits the cache
        box = (centre - 130.0, centre + 130.0)
        keys, lengths = rn.edge_lanes_in_box(*box)
        expected = [k for k in rn.lanes_in_box(*box) if k not in rn.connections]
        assert keys == expected
        assert lengths.dtype == np.float64
        assert lengths.tolist() == [rn.get_lane(k).length for k in expected]
        checked += len(keys)
    assert checked > 100
    assert not rn.grid.lanes_in_box(lo, lo + 130.0).flags.writeable


def test_follow_and_steer_is_follow_road_then_steering_control():
    """The traffic cars' fused lookup changes lanes and steers exactly as the two calls did."""
    from av_clpf.worlds.road import SumoRoad
    from av_clpf.worlds.traffic import TrafficConfig, TrafficVehicle, random_route

    rn = build_road_network(sumo_net(str(SCENARIOS / "test3.net.xml.gz")))
    rng = np.random.default_rng(7)
    edge_lanes = [k for k in rn.lanes if k not in rn.connections]
    changed = 0
    for i in range(300):
        key = edge_lanes[int(rng.integers(len(edge_lanes)))]
        lane = rn.get_lane(key)
        s = float(rng.uniform(0.0, lane.length)) if i % 2 else lane.length - float(rng.uniform(0.0, 3.0))
        route = random_route(rn, key, 3, np.random.default_rng(i))
        cars = []
        for _ in range(2):
            road = SumoRoad(rn, np_random=np.random.default_rng(i))
            car = TrafficVehicle(
                road, lane.position(s, 0.3), lane.heading_at(s) + 0.05, 8.0, key, 10.0, list(route),
                TrafficConfig(),
            )  # fmt: skip
            road.vehicles.append(car)
            cars.append(car)
        a, b = cars
        steer_a = a.follow_and_steer()
        b.follow_road()
        steer_b = b.steering_control(b.target_lane_index)
        assert steer_a == steer_b
        assert a.target_lane_index == b.target_lane_index
        changed += a.target_lane_index != key
    assert changed > 20


def test_a_short_simulation_generates_only_the_traffic_it_reaches():
    """Traffic chunks come a quarter chunk ahead of need from the start on: the warm-up loads the
    first chunk alone, the second comes once the simulation nears its start."""
    env = load_environment("train")
    g = Grounding(env)
    config = SumoLoopConfig(warmup=20.0, traffic_chunk=300.0)
    with tempfile.TemporaryDirectory() as folder:
        world = SumoWorld(env, g, config, 0, Path(folder))
        world.start()
        try:
            assert world.traffic.next_chunk == 1
            world._advance(300.0 - 75.0 - 20.0 - 1.0)
            assert world.traffic.next_chunk == 1
            world._advance(2.0)
            assert world.traffic.next_chunk == 2
        finally:
            world.close()


def _pursuit_reference(car, lane, lon):
    """The pure-pursuit angle with the clamps as ``max``/``min`` calls (as first written)."""
    import math

    lookahead = max(car.pursuit_min, car.speed * car.pursuit_time)
    tx, ty = lane.position_xy(lon + lookahead, 0.0)
    px, py = car.position.tolist()
    dx, dy = tx - px, ty - py
    dist = max(math.hypot(dx, dy), 1e-6)
    alpha = (math.atan2(dy, dx) - car.heading + math.pi) % (2 * math.pi) - math.pi
    beta = math.asin(max(-1.0, min(1.0, car.wheelbase * math.sin(alpha) / dist)))
    steer = math.atan(2 * math.tan(beta))
    return max(-car.MAX_STEERING_ANGLE, min(car.MAX_STEERING_ANGLE, steer))


def _idm_reference(car, front, gap):
    """highway-env's IDM acceleration with ``max``/``min`` calls (as first written)."""
    import math

    v0 = max(min(car.target_speed, car.lane.speed_limit), 1e-2)
    v = max(car.speed, 0.0)
    acc = car.COMFORT_ACC_MAX * (1.0 - (v / v0) ** car.DELTA)
    if front is not None:
        dv = v - front.speed * math.cos(front.heading - car.heading)
        ab = math.sqrt(-car.COMFORT_ACC_MAX * car.COMFORT_ACC_MIN)
        d_star = car.DISTANCE_WANTED + v * car.TIME_WANTED + v * dv / (2 * ab)
        acc -= car.COMFORT_ACC_MAX * (d_star / max(gap, 1e-2)) ** 2
    return acc


def test_pursuit_and_idm_equal_their_max_min_forms():
    """The clamps spelled out as comparisons give the same floats as the ``max``/``min`` forms,
    also at the clamps (off-lane cars steer fully, stopped and reversing speeds, tiny gaps)."""
    from av_clpf.worlds.road import SumoRoad
    from av_clpf.worlds.traffic import TrafficConfig, TrafficVehicle

    rn = build_road_network(sumo_net(str(SCENARIOS / "test3.net.xml.gz")))
    rng = np.random.default_rng(11)
    edge_lanes = [k for k in rn.lanes if k not in rn.connections]
    road = SumoRoad(rn, np_random=np.random.default_rng(0))
    clamped = 0
    for i in range(400):
        key = edge_lanes[int(rng.integers(len(edge_lanes)))]
        lane = rn.get_lane(key)
        s = float(rng.uniform(-2.0, lane.length + 2.0))
        lateral = float(rng.normal(0.0, 3.0 if i % 3 else 0.2))
        speed = float(rng.choice([0.0, -0.0, 1e-3, rng.uniform(0.0, 15.0), 40.0]))
        car = TrafficVehicle(
            road, lane.position(s, lateral), lane.heading_at(s) + float(rng.normal(0.0, 1.0)), speed, key,
            float(rng.choice([0.0, 5.0, 11.0, 30.0])), None, TrafficConfig(),
        )  # fmt: skip
        front = car if i % 4 else None
        gap = float(rng.choice([-1.0, 0.0, 1e-2, 0.005, rng.uniform(0.0, 50.0)]))
        lon = road.coordinates(car, key)[0]
        steer = car._pursuit(lane, lon)
        assert steer == _pursuit_reference(car, lane, lon)
        assert car.idm(front, gap) == _idm_reference(car, front, gap)
        clamped += abs(steer) == car.MAX_STEERING_ANGLE
    assert clamped > 20


def test_calibrate_drives_blocks_in_pieces_and_keeps_whole_blocks():
    """``drive_exploring`` submits a block's episodes in pieces of :data:`HIGHWAY_PIECE` and
    returns whole blocks' rows, those of driving the block at once (highway-env's episodes do not
    depend on the ones before them in a block)."""
    from av_clpf.experiments.calibration import HIGHWAY_PIECE, drive_exploring
    from av_clpf.worlds.calibrate import CalibrateConfig, ExploreBlock, explore_block

    config = CalibrateConfig(periods=1, highway_block=HIGHWAY_PIECE + 1, workers=1)
    rows, episodes = drive_exploring("crossing", "highway-env", config, 4, progress=False)
    whole, n = explore_block(ExploreBlock("highway-env", "crossing", 4, 0, HIGHWAY_PIECE + 1, 0.5))
    assert episodes == n == HIGHWAY_PIECE + 1
    assert np.array_equal(rows, whole)
