"""The highway-env AV world (paper Section VI-A-2): SUMO -> highway-env conversion invariants,
the gymnasium env (check_env, determinism), bad networks, and rendered rollouts."""

from __future__ import annotations

import hashlib
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sumo

from av_clpf.errors import InputError
from av_clpf.scenarios import scenarios_root
from av_clpf.worlds.grounding import sumo_net
from av_clpf.worlds.lane import SumoLane
from av_clpf.worlds.road_network import build_road_network, end_node, start_node
from av_clpf.worlds.sumo_intersection import EGO_COLOR, SumoIntersectionEnv

BIN = Path(sumo.SUMO_HOME) / "bin"
SCENARIOS = scenarios_root() / "av"


def cross(tmp_path: Path, lanes: int = 2, width: float | None = None, allow: str | None = None) -> Path:
    """A 4-arm cross C with ``lanes`` lanes per direction (netconvert), N-S and E-W."""
    pos = {"C": (0, 0), "N": (0, 150), "E": (150, 0), "S": (0, -150), "W": (-150, 0)}
    nodes = ET.Element("nodes")
    for nid, (x, y) in pos.items():
        ET.SubElement(nodes, "node", id=nid, x=str(x), y=str(y), type="priority")
    edges = ET.Element("edges")
    for arm in "NESW":
        for u, v in ((arm, "C"), ("C", arm)):
            attrib = {"from": u, "to": v, "numLanes": str(lanes), "speed": "13.89"}
            if width is not None:
                attrib["width"] = str(width)
            if allow is not None:
                attrib["allow"] = allow
            ET.SubElement(edges, "edge", id=f"{u}{v}", attrib=attrib)
    nod, edg, out = tmp_path / "x.nod.xml", tmp_path / "x.edg.xml", tmp_path / "x.net.xml"
    ET.ElementTree(nodes).write(nod)
    ET.ElementTree(edges).write(edg)
    subprocess.run(
        [BIN / "netconvert", "-n", nod, "-e", edg, "-o", out, "--no-warnings"],
        check=True,
        capture_output=True,
    )
    return out


@pytest.fixture(scope="module")
def cross_net(tmp_path_factory) -> Path:
    return cross(tmp_path_factory.mktemp("cross"))


def _passenger_edges(net):
    return [
        e
        for e in net.getEdges(withInternal=False)
        if e.getFunction() in ("", "normal") and e.allows("passenger")
    ]


@pytest.mark.parametrize("name", ["train", "test2"])
def test_every_passenger_lane_present_in_order(name):
    net = sumo_net(str(SCENARIOS / f"{name}.net.xml.gz"))
    rn = build_road_network(net)
    for edge in _passenger_edges(net):
        kept = [ln for ln in edge.getLanes() if ln.allows("passenger") and ln.getWidth() >= 1.0]
        road = rn.graph[start_node(edge.getID())][end_node(edge.getID())]
        assert len(road) == len(kept)
        for i, lane in enumerate(road):  # highway lane 0 = SUMO's leftmost (highest index)
            assert lane.sumo_lanes == (kept[len(kept) - 1 - i].getID(),)


def test_lane_order_is_left_to_right_on_screen(cross_net):
    rn = build_road_network(sumo_net(str(cross_net)))
    for edge in ("NC", "CE", "SC", "WC"):
        a, b = start_node(edge), end_node(edge)
        left, right = rn.get_lane((a, b, 0)), rn.get_lane((a, b, 1))
        s = left.length / 2
        # highway-env's lateral axis points to the right of travel: lane 1 sits at +lateral of lane 0
        _, lat = left.local_coordinates(right.position(s, 0.0))
        assert lat == pytest.approx(right.width, rel=0.05)
        assert rn.edge_lanes[edge] == ((a, b, 1), (a, b, 0))  # SUMO order: rightmost first


def test_y_axis_flipped(cross_net):
    rn = build_road_network(sumo_net(str(cross_net)))
    north = rn.get_lane((start_node("SC"), end_node("SC"), 0))  # S -> C drives north in SUMO
    east = rn.get_lane((start_node("WC"), end_node("WC"), 0))
    assert north.heading_at(north.length / 2) == pytest.approx(-np.pi / 2, abs=1e-6)  # up on screen
    assert east.heading_at(east.length / 2) == pytest.approx(0.0, abs=1e-6)
    # right-hand traffic: the northbound road lies east of the southbound one
    south = rn.get_lane((start_node("CS"), end_node("CS"), 0))
    assert north.position(10, 0)[0] > south.position(south.length - 10, 0)[0]


@pytest.mark.parametrize("name", ["train", "test1", "test3"])
def test_connectivity_preserved(name):
    from av_clpf.road import load_environment

    net = sumo_net(str(SCENARIOS / f"{name}.net.xml.gz"))
    rn = build_road_network(net)
    kept = set(rn.sumo_lane_index)
    pairs = set()
    for edge in _passenger_edges(net):
        for to_edge, conns in edge.getOutgoing().items():
            for c in conns:
                if (
                    c.getFromLane().getID() in kept
                    and c.getToLane().getID() in kept
                    and c.allows("passenger")
                ):
                    pairs.add((rn.lane_of(c.getFromLane().getID()), rn.lane_of(c.getToLane().getID())))
                    assert rn.connection_road(edge.getID(), to_edge.getID()) is not None
    lifted = {(c.from_lane, c.to_lane) for c in rn.connections.values()}
    assert pairs == lifted
    env = load_environment(SCENARIOS / f"{name}.toml")
    graph = env.meta.graph
    for k, chain in enumerate(graph.approach_edges):
        for t in graph.movements[k]:
            if t >= 0:
                path = rn.shortest_path(start_node(chain[0]), end_node(graph.approach_edges[t][-1]))
                assert path and path[0] == start_node(chain[0])
                assert all(b in rn.graph[a] for a, b in zip(path[:-1], path[1:], strict=True))
    first, last = graph.approach_edges[0][0], graph.approach_edges[-1][-1]
    assert rn.shortest_path(start_node(first), end_node(last))  # across the whole network


def test_lane_coordinates_and_closest_lane():
    rn = build_road_network(sumo_net(str(SCENARIOS / "test3.net.xml.gz")))
    rng = np.random.default_rng(0)
    keys = [k for k in rn.lanes if k not in rn.connections]
    for i in rng.choice(len(keys), 40, replace=False):
        key = keys[int(i)]
        lane = rn.get_lane(key)
        s = float(rng.uniform(0.2, 0.8) * lane.length)
        lat = float(rng.uniform(-0.3, 0.3))
        p = lane.position(s, lat)
        lon2, lat2 = lane.local_coordinates(p)
        assert np.allclose(lane.position(lon2, lat2), p, atol=1e-6)
        found = rn.get_closest_lane_index(lane.position(s, 0.0), lane.heading_at(s))
        assert np.allclose(
            rn.get_lane(found).position(*rn.get_lane(found).local_coordinates(p)), p, atol=1e-6
        )
        assert abs(rn.get_lane(found).local_coordinates(p)[1]) <= abs(lat) + 1e-6
    # a route narrowing from several lanes to one does not raise (upstream IndexError)
    lane = SumoLane(np.array([[0.0, 0.0], [10.0, 0.0]]), 3.0, 10.0, (0, 0), ("x_0",), 10.0)
    assert lane.local_coordinates(np.array([-2.0, 1.0])) == pytest.approx((-2.0, 1.0))
    multi = next(k for k in keys if len(rn.graph[k[0]][k[1]]) > 1)
    route = [(multi[0], multi[1], len(rn.graph[multi[0]][multi[1]]) - 1)]
    nxt = next(iter(rn.graph[multi[1]]))
    route.append((multi[1], nxt, None))
    rn.position_heading_along_route(route, 5.0, 0.0, route[0])


def _numpy_projection(lane: SumoLane, point: np.ndarray) -> tuple[float, float]:
    """The projection the kernel replaced: clip and argmin over the segments in numpy."""
    px, py = float(point[0]), float(point[1])
    dx, dy = px - lane.p0[:, 0], py - lane.p0[:, 1]
    proj = dx * lane.u[:, 0] + dy * lane.u[:, 1]
    t = np.clip(proj, 0.0, lane.seg_length)
    cx, cy = dx - t * lane.u[:, 0], dy - t * lane.u[:, 1]
    i = int(np.argmin(cx * cx + cy * cy))
    end = (i == 0 and proj[0] < 0) or (i == len(t) - 1 and proj[i] > lane.seg_length[i])
    lon = float(lane.s0[i] + (proj[i] if end else t[i]))
    return lon, float(dy[i] * lane.u[i, 0] - dx[i] * lane.u[i, 1])


def test_projection_kernel_is_numpy_bit_for_bit():
    rn = build_road_network(sumo_net(str(SCENARIOS / "test3.net.xml.gz")))
    rng = np.random.default_rng(1)
    lanes = [lane for lane in rn.lanes.values() if len(lane.seg_length) > 1]
    assert len(lanes) > 100
    checked = 0
    for i in rng.choice(len(lanes), 120, replace=False):
        lane = lanes[int(i)]
        lo, hi = lane.points.min(axis=0) - 10.0, lane.points.max(axis=0) + 10.0
        # random points around the lane, its vertices and its segment midpoints (ties)
        points = np.vstack(
            [rng.uniform(lo, hi, (20, 2)), lane.points, 0.5 * (lane.points[1:] + lane.points[:-1])]
        )
        for p in points:
            assert lane.local_coordinates(p) == _numpy_projection(lane, p)
            checked += 1
    assert checked > 3000


def test_closest_lane_and_signal_letters_as_before():
    """The closest-lane kernel picks numpy's lane; the kept phase ends give signal_letter's letters."""
    from av_clpf.road.network import signal_letter
    from av_clpf.worlds.lane import _wrap

    rn = build_road_network(sumo_net(str(SCENARIOS / "test3.net.xml.gz")))
    grid, rng = rn.grid, np.random.default_rng(3)

    def numpy_closest(position, heading):
        segs = grid.cells.get(grid._cell_of(position[0], position[1]))
        if segs is None or len(segs) == 0:
            return None
        d = position[None, :2] - grid.p0[segs]
        proj = d[:, 0] * grid.u[segs, 0] + d[:, 1] * grid.u[segs, 1]
        c = d - grid.u[segs] * np.clip(proj, 0.0, grid.seg_length[segs])[:, None]
        cost = np.hypot(c[:, 0], c[:, 1])
        if heading is not None:
            cost = cost + 4.0 * np.abs(_wrap(heading - grid.heading[segs]))
        return int(grid.owner[segs[int(np.argmin(cost))]])

    lo, hi = grid.p0.min(axis=0), grid.p0.max(axis=0)
    cases = [(rng.uniform(lo, hi), None if i % 5 == 0 else float(rng.uniform(-4, 4))) for i in range(2000)]
    cases += [
        (p, float(h))
        for lane in list(rn.lanes.values())[:100]
        for p, h in zip(lane.points[:-1], lane.headings, strict=True)
    ]
    assert all(grid.closest(p, h, 4.0) == numpy_closest(p, h) for p, h in cases)
    assert rn.tls_programs
    for tls, plan in rn.tls_programs.items():
        ends = np.cumsum(plan[0])
        for t in np.concatenate([ends, rng.uniform(0.0, 3 * ends[-1], 50), np.arange(0.0, ends[-1], 1 / 15)]):
            for index in range(-1, len(plan[1][0]) + 1):
                expected = signal_letter(plan, index, float(t)) if index >= 0 else "O"
                assert rn.tls_state(tls, index, float(t)) == expected


def test_collision_candidates_keep_every_pair_highway_env_would_touch():
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle

    from av_clpf.worlds.road import COLLISION_RANGE, SEPARATION_MARGIN, _collision_candidates

    road = Road(RoadNetwork.straight_road_network(1))
    rng = np.random.default_rng(2)
    dt = 1 / 15
    touching = left_out = 0
    for _ in range(3000):
        scale = float(rng.choice([3.0, 6.0, 9.0]))
        a, b = (
            Vehicle(road, rng.uniform(-scale, scale, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0, 15))
            for _ in range(2)
        )
        body = np.array([(*v.position, v.heading, v.speed, v.LENGTH, v.WIDTH, v.diagonal) for v in (a, b)])
        kept = len(_collision_candidates(body, dt, COLLISION_RANGE, SEPARATION_MARGIN)) == 1
        intersecting, will_intersect, _ = a._is_colliding(b, dt)
        touching += intersecting or will_intersect
        left_out += not kept
        if intersecting or will_intersect:
            assert kept
    assert touching > 300 and left_out > 1000  # both cases occur, and the filter does filter


def test_check_env():
    from gymnasium.utils.env_checker import check_env

    try:
        import gymnasium

        import av_clpf.envs  # noqa: F401

        env = gymnasium.make("av_clpf/SumoIntersection-v0", render_mode="rgb_array")
    except Exception:  # registration belongs to av_clpf.envs; fall back on the class
        env = SumoIntersectionEnv(render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["action_mask"].shape == (16,)


def _rollout(seed: int, steps: int = 12):
    env = SumoIntersectionEnv("train", render_mode="rgb_array")
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [obs]
    digest = hashlib.sha256()
    for _ in range(steps):
        action = int(rng.choice(np.flatnonzero(info["action_mask"])))
        obs, reward, terminated, truncated, info = env.step(action)
        trace.append((obs, reward, terminated, truncated, info["c1"], info["c2"], round(info["speed"], 9)))
        digest.update(env.render().tobytes())
        if terminated or truncated:
            obs, info = env.reset()
    return trace, digest.hexdigest()


def test_same_seed_same_episode():
    a, b = _rollout(3), _rollout(3)
    assert a == b
    assert _rollout(4)[1] != a[1]


def test_footpath_network_is_an_input_error(tmp_path):
    net = cross(tmp_path, lanes=1, allow="pedestrian")
    with pytest.raises(InputError) as exc:
        build_road_network(sumo_net(str(net)), source=str(net))
    assert "drawable passenger lane" in str(exc.value) and "\n" not in str(exc.value)


def test_too_narrow_lanes_are_an_input_error(tmp_path):
    from av_clpf.road import load_environment

    net = tmp_path / "narrow.net.xml"
    subprocess.run(
        [
            BIN / "netgenerate",
            "--grid",
            "--grid.number=3",
            "--grid.length=100",
            "--default.lanewidth=0.8",
            "--no-turnarounds",
            "-o",
            net,
            "--no-warnings",
        ],
        check=True,
        capture_output=True,
    )
    load_environment(net)  # the tabular AV domain accepts it; highway-env cannot draw it
    with pytest.raises(InputError) as exc:
        SumoIntersectionEnv(str(net))
    assert "drawable" in str(exc.value) and "\n" not in str(exc.value)


def test_render_smoke_frames_the_ego_at_a_visible_size_with_a_legend():
    from av_clpf.core.config import DeployConfig, HumanConfig, TrainConfig
    from av_clpf.core.deployment import deployment_policy
    from av_clpf.experiments.deploying import Deployment
    from av_clpf.experiments.domains import load_environment
    from av_clpf.experiments.runs import RunSpec
    from av_clpf.worlds.replay import av_frames

    env = load_environment("av", "train")
    spec = RunSpec("av", "train", "ignorant", 0, HumanConfig(), TrainConfig(), DeployConfig())
    deployed = Deployment(spec, None, env, None, deployment_policy(env.mdp, None, spec.deploy))
    frames = []
    for frame in av_frames(deployed, episodes=1, seed=0, size=(320, 240)):
        frames.append(frame)
        if len(frames) >= 8:
            break
    assert len(frames) == 8
    from av_clpf.worlds.graphics import CameraConfig

    car = 5.0 * 2.0 * CameraConfig().min_scaling ** 2  # a 5 m x 2 m car at the widest zoom [px]
    for f in frames:
        assert f.shape == (240, 320, 3) and f.dtype == np.uint8 and f.std() > 5
        ego = (np.abs(f.astype(int) - np.array(EGO_COLOR)).sum(axis=2) < 60).sum()
        assert ego >= 0.6 * car  # in view, at least ~30 x 12 px (outline and lights in other colours)
        assert f[-20:].mean() < f[100:140].mean()  # the legend's dark panel along the bottom


def test_camera_frames_the_ego_and_the_point_ahead():
    from av_clpf.worlds.graphics import Camera, CameraConfig

    cfg = CameraConfig(lookahead=40.0, beyond=12.0, behind=5.0, margin=6.0, min_scaling=6.0, max_scaling=10.0)
    cam = Camera(cfg)
    ego = np.array([100.0, 50.0])
    # 20 m ahead (down the screen): from 5 m behind to 32 m ahead, 6 m margins -> 49 m in 400 px
    centre, scaling = cam.target(ego, ego + [0.0, 20.0], (600.0, 400.0))
    assert centre == pytest.approx([100.0, 63.5]) and scaling == pytest.approx(400 / 49)
    far, far_scaling = cam.target(ego, ego + [0.0, 100.0], (600.0, 400.0))  # beyond the lookahead
    assert far == pytest.approx([100.0, 73.5]) and far_scaling == 6.0  # 400 / 69 clipped up to 6
    assert cam.target(ego, ego, (600.0, 400.0)) == (pytest.approx(ego), 10.0)  # at the point: closest
    first = cam.view(ego, ego + [0.0, 20.0], (600.0, 400.0))
    second = cam.view(ego + [0.0, 10.0], ego + [0.0, 20.0], (600.0, 400.0))  # eased, not jumped
    target = cam.target(ego + [0.0, 10.0], ego + [0.0, 20.0], (600.0, 400.0))
    assert second[0] == pytest.approx(first[0] + cfg.easing * (target[0] - first[0]))
    assert cam.view(ego + [500.0, 0.0], None, (600.0, 400.0))[0] == pytest.approx(ego + [500.0, 0.0])  # jump


def test_highway_rollouts_keys():
    from av_clpf.core.solvers import solve
    from av_clpf.experiments.domains import load_environment
    from av_clpf.worlds.replay import highway_rollouts

    env = load_environment("av", "train")
    out = highway_rollouts(env, solve(env.mdp).policy, episodes=2, seed=0)
    for key in (
        "violations",
        "violations_ci95",
        "c1",
        "c2",
        "reward",
        "reward_ci95",
        "success",
        "collisions",
        "steps",
        "episodes",
    ):
        assert key in out
    assert out["episodes"] == 2 and out["reward"] == pytest.approx(-out["steps"] * 1.0)


def test_obstruction_is_read_from_traffic():
    from av_clpf.worlds.traffic import TrafficVehicle

    env = SumoIntersectionEnv("train")
    env.reset(seed=0)
    world, approach = env.world, env.loop.approach
    env.road.vehicles = [env.ego]
    env.road._by_lane = None
    env.road._occupancy = None
    assert not world.obstructed(approach)
    foes = world.foe_links(approach)
    junction = env.graph.junction_ids[int(env.graph.to_junction[approach])]
    lane_key = next(
        k for k, c in env.network.connections.items() if c.junction == junction and c.link_index in foes
    )
    lane = env.network.get_lane(lane_key)
    other = TrafficVehicle(
        env.road, lane.position(lane.length / 2, 0.0), lane.heading_at(lane.length / 2), 3.0, lane_key
    )
    env.road.vehicles.append(other)
    env.road._by_lane = None
    env.road._occupancy = None
    assert world.obstructed(approach)
    state = env.loop.observe()
    assert env.environment.meta.paper_state(np.array([state]))["o"][0] == 1


class _Leader:
    """A scripted leader: cruises at 9 m/s for 2 s, then brakes at 6 m/s^2 to a stop and stands."""

    def __init__(self, vehicle) -> None:
        self.vehicle = vehicle
        self.t = 0.0

    def act(self, action=None) -> None:
        v = self.vehicle
        v.follow_road()
        acc = 0.0 if self.t < 2.0 else -min(6.0, v.speed * 15)  # to a stop within the substep
        v.action = {"steering": v.steering_control(v.target_lane_index), "acceleration": acc}
        self.t += 1.0 / 15


def _straight_approach(env, length: float = 100.0) -> int:
    """An approach of the training grid with a long straight first edge."""
    g = env.graph
    for k, chain in enumerate(g.approach_edges):
        lane = env.network.get_lane(env.network.edge_lanes[chain[0]][0])
        if lane.length >= length:
            return k
    raise AssertionError("no long approach")


def test_scripted_leader_is_followed_without_a_collision():
    from av_clpf.road.actions import Modulation, action_index
    from av_clpf.worlds.traffic import TrafficVehicle

    env = SumoIntersectionEnv("train", config={"density": 0.0})
    env.reset(seed=0)
    world = env.world
    k = _straight_approach(env)
    lane_key = env.network.edge_lanes[env.graph.approach_edges[k][0]][0]
    lane = env.network.get_lane(lane_key)
    # Put the ego at the start of the approach at 9 m/s, a leader 25 m ahead of it at 9 m/s.
    ego = world.ego
    ego.position, ego.heading, ego.speed = lane.position(2.0, 0.0), lane.heading_at(2.0), 9.0
    ego.lane_index = ego.target_lane_index = lane_key
    ego.lane = lane
    world.route(k, [])
    leader = TrafficVehicle(
        env.road, lane.position(27.0, 0.0), lane.heading_at(27.0), 9.0, lane_key, 9.0, [lane_key]
    )
    leader.act = _Leader(leader).act
    env.road.vehicles = [ego, leader]
    env.road._by_lane = None
    env.loop.plan = []
    state = env.loop.observe()
    canon = int(env.grounding.canonical[k])
    gaps = []
    for step in range(12):
        a = action_index(canon, Modulation.ACCELERATE if step % 2 else Modulation.NOTHING)
        state, _, terminated, truncated, info = env.step(int(a))
        assert not info["collision"] and not leader.crashed and not ego.crashed
        gaps.append(float(np.hypot(*(leader.position - ego.position))) - ego.LENGTH)
        if terminated or truncated:
            break
    # The leader stands; the ego came to a stop behind it, about the minimum gap away.
    assert abs(leader.speed) < 1e-9 and ego.speed < 0.5
    assert min(gaps) > 1.0 and gaps[-1] < 3 * ego.config.min_gap


class _Standing:
    """A scripted car that stands where it is."""

    def __init__(self, vehicle) -> None:
        self.vehicle = vehicle

    def act(self, action=None) -> None:
        self.vehicle.action = {"steering": 0.0, "acceleration": 0.0}


def test_ego_behind_a_car_bound_for_another_connection_stops_without_a_collision():
    """Leaving a junction, the ego keeps its gap to a car standing just beyond it on its lane
    (bound for another connection of that lane). highway-env pops the connection lane off the
    route when the ego's centre is within half a car of its end, while lane tracking keeps the
    ego on it until its centre leaves: the leader search went blind for those ~3 m, the ego
    followed its command up to 5 m/s and struck the car (3 of 5 at-fault collisions, test3)."""
    from av_clpf.worlds.traffic import TrafficVehicle

    env = SumoIntersectionEnv("train", config={"density": 0.0})
    env.reset(seed=0)
    world, net = env.world, env.network
    conn, mine, theirs = next(
        (c, outs[0], outs[1])
        for c in net.connections.values()
        if net.get_lane(c.lane).length > 8.0 and net.get_lane(c.to_lane).length > 20.0
        for outs in [net.connections_from.get(c.to_lane, [])]
        if len(outs) >= 2
    )
    lane, after = net.get_lane(conn.lane), net.get_lane(conn.to_lane)
    ego = world.ego
    s0 = lane.length - 2.4  # a crawl toward the car, as in the collisions
    ego.position, ego.heading, ego.speed = lane.position(s0, 0.0), lane.heading_at(s0), 1.5
    ego.lane_index = ego.target_lane_index = conn.lane
    ego.lane = lane
    ego.route = [conn.lane, conn.to_lane, mine.lane, mine.to_lane]
    other = TrafficVehicle(
        env.road,
        after.position(5.3, 0.0),
        after.heading_at(5.3),
        0.0,
        conn.to_lane,
        0.0,
        [conn.to_lane, theirs.lane, theirs.to_lane],
    )
    other.act = _Standing(other).act
    env.road.vehicles = [ego, other]
    env.road._by_lane = None
    command, dt = ego.speed, world.substep_length
    for _ in range(45):  # 3 s of the decision loop's ramp toward 9 m/s
        command = min(command + ego.config.max_accel * dt, 9.0)
        out = world.substep(command, None, 6.0)
        assert not out.collision and not ego.crashed and not other.crashed
    bumper_gap = float(np.hypot(*(other.position - ego.position))) - ego.LENGTH
    assert ego.speed < 0.5 and bumper_gap > 1.0


def test_ego_standing_across_the_line_waits_for_an_obstructed_junction():
    """An ego that stopped with its front over the stop line (the wait in the stop-line bin
    rolls on a metre or more) is on the connection lane once its centre is near the line; it
    still waits while a foe is in the junction, and goes once it is clear. The rules used to
    be skipped there, and the ego pulled out in front of priority cars (2 of 5 at-fault
    collisions, test3)."""
    from av_clpf.worlds.traffic import TrafficVehicle

    env = SumoIntersectionEnv("train", config={"density": 0.0})
    env.reset(seed=0)
    world, g, net = env.world, env.graph, env.network
    k, target = next(
        (k, int(t)) for k in range(g.num_approaches) if world.foe_links(k) for t in g.movements[k] if t >= 0
    )
    conn = world.connection(net.edge_lanes[g.approach_edges[k][-1]][0], g.approach_edges[target][0])
    junction = g.junction_ids[int(g.to_junction[k])]
    foe_key = next(
        c.lane
        for c in net.connections.values()
        if c.junction == junction and c.link_index in world.foe_links(k)
    )
    lane, foe_lane = net.get_lane(conn.lane), net.get_lane(foe_key)
    ego = world.ego
    ego.position, ego.heading, ego.speed = lane.position(0.2, 0.0), lane.heading_at(0.2), 0.0
    ego.lane_index = ego.target_lane_index = conn.lane
    ego.lane = lane
    ego.route = [conn.lane, conn.to_lane]
    world._approach, world._plan = k, [target]
    foe = TrafficVehicle(
        env.road,
        foe_lane.position(foe_lane.length / 2, 0.0),
        foe_lane.heading_at(foe_lane.length / 2),
        0.0,
        foe_key,
    )
    foe.act = _Standing(foe).act
    env.road.vehicles = [ego, foe]
    env.road._by_lane = env.road._occupancy = None
    start = ego.position.copy()
    command, dt = 0.0, world.substep_length
    for _ in range(15):
        command = min(command + ego.config.max_accel * dt, 9.0)
        world.substep(command, None, 6.0)
    assert ego.speed < 0.5 and float(np.hypot(*(ego.position - start))) < 0.5
    env.road.vehicles = [ego]  # the junction is clear: it goes
    env.road._by_lane = env.road._occupancy = None
    for _ in range(15):
        command = min(command + ego.config.max_accel * dt, 9.0)
        world.substep(command, None, 6.0)
    assert ego.speed > 2.0


def test_ego_takes_a_slow_turn_slowing_before_the_line_and_within_its_lane():
    """The lane limits ahead are kept across the stop line: highway-env pops the lane off the
    route when the front reaches its end while the ego's own lane is kept until its centre
    leaves it, and the speed ceiling used to let go there, so the ego sped into a slow turn and
    braked at 9 m/s^2 inside it (c2 in the stop-line bin)."""
    from av_clpf.road.actions import Direction
    from av_clpf.worlds.traffic import LANE_TOLERANCE, _over_edge

    env = SumoIntersectionEnv("train", config={"density": 0.0})
    env.reset(seed=0)
    world, g, net = env.world, env.graph, env.network
    tolerance = world.ego.limit_factor
    # a right turn (SUMO's turning speed 6.08 m/s on the training grid, a ~5 m radius)
    k, target, conn = next(
        (k, int(t), c)
        for k in range(g.num_approaches)
        if not g.traffic_light[k] and (t := g.movements[k, Direction.RIGHT]) >= 0
        for c in [world.connection(net.edge_lanes[g.approach_edges[k][-1]][0], g.approach_edges[int(t)][0])]
        if net.get_lane(c.lane).speed_limit * tolerance < 8.0 and net.get_lane(c.from_lane).length > 40
    )
    lane = net.get_lane(conn.from_lane)
    ego = world.ego
    s0 = lane.length - 30.0
    ego.position, ego.heading, ego.speed = lane.position(s0, 0.0), lane.heading_at(s0), 9.0
    ego.lane_index = ego.target_lane_index = conn.from_lane
    ego.lane = lane
    env.road.vehicles = [ego]
    env.road._by_lane = None
    world._approach = k
    world.route(k, [target], crossing=True)
    turn_limit = net.get_lane(conn.lane).speed_limit * tolerance
    decels, in_turn, over = [], [], []
    for _ in range(60):
        v = ego.speed
        world.substep(9.0, None, 6.0)
        decels.append((v - ego.speed) / world.substep_length)
        over.append(_over_edge(ego))
        if tuple(ego.lane_index) == tuple(conn.lane):
            in_turn.append(ego.speed)
    assert in_turn, "the ego never reached the turn"
    assert max(decels) < world.g.config.hard_brake_decel
    assert max(in_turn) <= turn_limit + 0.5
    # ... and takes it within its lane (a 5 m wheelbase swept 1.8 m over the edge here)
    assert max(over) <= LANE_TOLERANCE


def test_collision_fault():
    from av_clpf.worlds.traffic import TrafficVehicle, collision_fault

    env = SumoIntersectionEnv("train", config={"density": 0.0})
    env.reset(seed=0)
    k = _straight_approach(env)
    lane_key = env.network.edge_lanes[env.graph.approach_edges[k][0]][0]
    lane = env.network.get_lane(lane_key)

    def car(s: float, speed: float):
        return TrafficVehicle(env.road, lane.position(s, 0.0), lane.heading_at(s), speed, lane_key)

    behind, ahead = car(10.0, 8.0), car(14.0, 0.0)
    assert collision_fault(behind, ahead, env.network)  # rear-end: the follower
    assert not collision_fault(ahead, behind, env.network)  # standing still: never
    # Crossing paths in a junction: the one whose link yields, else the later entrant.
    net = env.network
    junction, table = next((j, t) for j, t in net.prohibits.items() if any("1" in b for b in t.values()))
    yielding = next(i for i, bits in table.items() if "1" in bits)
    major = len(table[yielding]) - 1 - table[yielding].index("1")
    conns = {c.link_index: c for c in net.connections.values() if c.junction == junction}
    a, b = (TrafficVehicle(env.road, np.zeros(2), 0.0, 5.0, conns[i].lane) for i in (yielding, major))
    a.lane_index, b.lane_index = conns[yielding].lane, conns[major].lane  # inside the junction
    a.heading, b.heading = 0.0, np.pi / 2
    assert collision_fault(a, b, net) and not collision_fault(b, a, net)
    # Links with equal rights: the later entrant.
    a.lane_index = b.lane_index = conns[major].lane
    a.entered_junction, b.entered_junction = (junction, 2.0), (junction, 1.0)
    assert collision_fault(a, b, net) and not collision_fault(b, a, net)


def test_traffic_drives_on_the_ego_lanes():
    seen = 0
    for seed in range(4):
        env = SumoIntersectionEnv("train")
        env.reset(seed=seed)
        route = {tuple(e) for e in env.ego.route or ()}
        for _ in range(15):
            env.step(int(np.flatnonzero(env.mdp.action_mask[env.grounding.nearest_live_state(env.state)])[0]))
            seen += sum(1 for v in env.road.vehicles if v is not env.ego and tuple(v.lane_index) in route)
    assert seen > 0


def _leader_as_before(road, vehicle):
    """The leader search as it was: the own lane and the next two of the route, all listed first."""
    key = tuple(vehicle.lane_index)
    s = road.coordinates(vehicle, key)[0]
    path = [(key, 0.0)]
    route = vehicle.route or ()
    at = route.index(key) if key in route else None
    if at is not None:
        offset = road.network.get_lane(key).length
        for entry in route[at + 1 : at + 3]:
            path.append((tuple(entry), offset))
            offset += road.network.get_lane(tuple(entry)).length
    groups = road.vehicles_by_lane()
    for k, off in path:
        best, best_s = None, None
        for v, s_v in groups.get(k, ()):
            if v is vehicle:
                continue
            s_v += off
            if s_v >= s and (best_s is None or s_v < best_s):
                best, best_s = v, s_v
        if best is not None:
            return best, best_s - s
    return None, None


def test_leader_search_as_before():
    """The lazy leader search finds the same car at the same distance, bit for bit, wherever
    the old search looked ahead; where it did not (the route already popped at a lane end, or
    a neighbour lane of the route's road), a car found is on one of the route's next lanes."""
    env = SumoIntersectionEnv("train")
    found = blind = 0
    for seed in range(3):
        env.reset(seed=seed)
        for _ in range(12):
            env.step(int(np.flatnonzero(env.mdp.action_mask[env.grounding.nearest_live_state(env.state)])[0]))
            for v in env.road.vehicles:
                expected = _leader_as_before(env.road, v)
                got = env.road.leader(v)
                if expected[0] is not None or tuple(v.lane_index) in (v.route or ()):
                    assert got == expected
                    found += expected[0] is not None
                elif got[0] is not None:
                    assert tuple(got[0].lane_index) in env.road.lanes_ahead(v, 2)
                    blind += 1
    assert found > 20


class _Cruise:
    """A scripted car that keeps its lane and its speed."""

    def __init__(self, vehicle) -> None:
        self.vehicle = vehicle

    def act(self, action=None) -> None:
        v = self.vehicle
        v.follow_road()
        v.action = {"steering": v.steering_control(v.target_lane_index), "acceleration": 0.0}


def test_ego_moves_to_its_movement_lane_only_into_a_gap(tmp_path):
    """Near the junction the ego moves to the lane its movement leaves from only when MOBIL's
    safety criterion allows; with a car alongside in that lane it keeps its own and waits at the
    end of it rather than cross over. The move used to start whatever was there (5 of the 7
    at-fault collisions of the best agent on test3, highway-env, seed 0)."""
    from av_clpf.worlds.traffic import TrafficVehicle

    env = SumoIntersectionEnv(str(cross(tmp_path)), config={"density": 0.0})
    env.reset(seed=0)
    world, g, net = env.world, env.graph, env.network
    k, target, wanted, own = next(
        (k, int(t), froms[0], lane)
        for k in range(g.num_approaches)
        if g.approach_edges[k][-1].endswith("C")  # an arm into the centre
        for t in g.movements[k]
        if t >= 0
        for road in [net.connection_road(g.approach_edges[k][-1], g.approach_edges[int(t)][0])]
        for froms in [[c.from_lane for c in net.connections.values() if c.lane[:2] == road]]
        if len(froms) == 1
        for lane in net.edge_lanes[g.approach_edges[k][-1]]
        if lane != froms[0]
    )
    lane, beside = net.get_lane(own), net.get_lane(wanted)
    s0 = lane.length - 55.0  # within lane_change_distance
    ego = world.ego

    def start(with_car: bool):
        ego.position, ego.heading, ego.speed = lane.position(s0, 0.0), lane.heading_at(s0), 9.0
        ego.lane_index = ego.target_lane_index = own
        ego.lane, ego.crashed, ego.changing = lane, False, False
        env.road.vehicles = [ego]
        car = None
        if with_car:
            car = TrafficVehicle(
                env.road, beside.position(s0 - 2.0, 0.0), beside.heading_at(s0), 9.0, wanted, 9.0, [wanted]
            )
            car.act = _Cruise(car).act
            env.road.vehicles.append(car)
        env.road._by_lane = env.road._occupancy = None
        world._approach, world._plan, world._crossing = k, [target], False
        world.route(k, [target], crossing=True)
        return car

    start(with_car=False)
    assert tuple(ego.target_lane_index) == wanted
    car = start(with_car=True)
    assert tuple(ego.target_lane_index) == own and world._wanted_lane == wanted
    lateral, alongside = [], []
    for _ in range(150):  # 10 s at the decision loop's 9 m/s command
        out = world.substep(9.0, None, 6.0)
        assert not out.collision and not ego.crashed
        lateral.append(abs(net.get_lane(wanted).local_coordinates(ego.position)[1]))
        if abs(float(np.dot(car.position - ego.position, car.direction))) < car.LENGTH:
            alongside.append(lateral[-1])
        if tuple(ego.lane_index) in net.connections:
            break
    # it kept its lane while the car was alongside, then moved over before the line
    assert alongside and min(alongside) > 2.5
    assert tuple(ego.target_lane_index) in {wanted, *(c.lane for c in net.connections_from[wanted])}
    assert lateral[-1] < 0.5


def test_ego_coming_over_from_behind_a_standing_car_keeps_its_gap_to_it(tmp_path):
    """During a lane change the ego is on both lanes: it keeps its gap to the car ahead in the
    lane it leaves as well as in the one it moves to. Following only its own lane's car, an ego
    swerving out from close behind a car standing in a queue sped up once lane tracking put it
    on the new lane and clipped that car's corner (ingolstadt, highway-env, session 29)."""
    from av_clpf.worlds.traffic import TrafficVehicle

    env = SumoIntersectionEnv(str(cross(tmp_path)), config={"density": 0.0})
    env.reset(seed=0)
    world, g, net = env.world, env.graph, env.network
    k, own, wanted = next(
        (k, lanes[0], lanes[1])
        for k in range(g.num_approaches)
        if g.approach_edges[k][-1].endswith("C")
        for lanes in [net.edge_lanes[g.approach_edges[k][-1]]]
        if len(lanes) >= 2
    )
    lane, new = net.get_lane(own), net.get_lane(wanted)
    s0 = lane.length - 55.0
    side = np.sign(new.local_coordinates(lane.position(s0, 0.0))[1])  # toward the lane it leaves
    ego = world.ego
    # half-way over: on the new lane for lane tracking, its side still 0.6 m into the old one
    ego.position, ego.heading, ego.speed = new.position(s0, side * 1.8), new.heading_at(s0), 3.0
    ego.lane_index, ego.lane, ego.crashed = wanted, new, False
    ego.target_lane_index, ego.route = wanted, [wanted]
    ego.changing, ego.change_from, ego.target_speed, ego.stop_line = True, own, 9.0, None
    car = TrafficVehicle(env.road, lane.position(s0 + 7.0, 0.0), lane.heading_at(s0), 0.0, own, 0.0, [own])
    car.act = _Cruise(car).act
    env.road.vehicles = [ego, car]
    env.road._by_lane = env.road._occupancy = None
    world._approach, world._plan, world._crossing = k, [], False
    dt = 1.0 / env.world.cfg.highway.simulation_frequency
    for _ in range(60):  # 4 s: the change is under way, the standing car stays
        world._track_change()
        ego.act()
        env.road.act()
        env.road.step(dt)
        env.road._by_lane = env.road._occupancy = None
        assert not ego.crashed and not car.crashed
    # it came over only as far as the standing car left it room, and stands behind it
    assert ego.speed < 0.5
    ahead = float(np.dot(car.position - ego.position, car.direction))
    assert ahead > 0.5 * (ego.LENGTH + car.LENGTH)
