"""SUMO network reading for the AV domain (paper Section VI-A-2): link states, headings, turn
directions, passenger filtering, contraction and bad-network errors."""

from __future__ import annotations

import gzip
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sumo

from av_clpf.errors import InputError
from av_clpf.road import HEADINGS, load_environment, read_network
from av_clpf.road.mdp import LEFT, RIGHT, STRAIGHT, UTURN
from av_clpf.road.network import MAX_SIGNAL_PHASE, signal_letter, signal_plan, signal_runs, sumo_net

BIN = Path(sumo.SUMO_HOME) / "bin"

# A wheel: centre C with four spokes to N, E, S, W, and an outer ring through four corner
# bends. E-W is the major road (priority 3). Plus a footpath C-P and a railway NW-NE that a
# passenger car must never use.
NODES = {
    "C": (100, 100),
    "N": (100, 200),
    "E": (200, 100),
    "S": (100, 0),
    "W": (0, 100),
    "NE": (200, 200),
    "SE": (200, 0),
    "SW": (0, 0),
    "NW": (0, 200),
    "P": (60, 140),
}
ROADS = [
    ("W", "C", 3),
    ("C", "E", 3),
    ("N", "C", 1),
    ("C", "S", 1),
    ("N", "NE", 1),
    ("NE", "E", 1),
    ("E", "SE", 1),
    ("SE", "S", 1),
    ("S", "SW", 1),
    ("SW", "W", 1),
    ("W", "NW", 1),
    ("NW", "N", 1),
]


def wheel(tmp_path: Path, centre_type: str = "priority", extras: bool = True, name: str = "wheel") -> Path:
    """Build the wheel network with netconvert; ``centre_type`` is the SUMO type of C."""
    nodes = ET.Element("nodes")
    for nid, (x, y) in NODES.items():
        if nid == "P" and not extras:
            continue
        kind = centre_type if nid == "C" else "priority"
        ET.SubElement(nodes, "node", id=nid, x=str(x), y=str(y), type=kind)
    edges = ET.Element("edges")
    for a, b, prio in ROADS:
        for u, v in ((a, b), (b, a)):
            ET.SubElement(
                edges,
                "edge",
                id=f"{u}_{v}",
                attrib={"from": u, "to": v, "priority": str(prio), "numLanes": "1", "speed": "13.89"},
            )
    if extras:
        for u, v in (("C", "P"), ("P", "C")):
            ET.SubElement(
                edges, "edge", id=f"foot_{u}_{v}", attrib={"from": u, "to": v, "allow": "pedestrian"}
            )
        for u, v in (("NW", "NE"), ("NE", "NW")):
            ET.SubElement(edges, "edge", id=f"rail_{u}_{v}", attrib={"from": u, "to": v, "allow": "rail"})
    nod, edg = tmp_path / f"{name}.nod.xml", tmp_path / f"{name}.edg.xml"
    ET.ElementTree(nodes).write(nod)
    ET.ElementTree(edges).write(edg)
    out = tmp_path / f"{name}.net.xml"
    subprocess.run(
        [BIN / "netconvert", "-n", nod, "-e", edg, "-o", out, "--no-warnings"],
        check=True,
        capture_output=True,
    )
    return out


def approach(graph, first_edge: str) -> int:
    """Index of the approach whose chain starts with ``first_edge``."""
    hits = [k for k, chain in enumerate(graph.approach_edges) if chain[0] == first_edge]
    assert len(hits) == 1, (first_edge, graph.approach_edges)
    return hits[0]


@pytest.fixture(scope="module")
def wheel_net(tmp_path_factory) -> Path:
    return wheel(tmp_path_factory.mktemp("wheel"))


def test_passenger_filter_and_contraction(wheel_net, tmp_path):
    g = read_network(wheel_net)
    used = {e for chain in g.approach_edges for e in chain}
    assert not any(e.startswith(("foot_", "rail_")) for e in used)
    # Corner bends and the footpath end P are contracted or dropped; only C, N, E, S, W remain.
    assert sorted(g.junction_ids) == ["C", "E", "N", "S", "W"]
    assert ("N_NE", "NE_E") in g.approach_edges
    # Without the footpath and railway the passenger graph is the same.
    bare = read_network(wheel(tmp_path, extras=False, name="bare"))
    assert bare.approach_edges == g.approach_edges


def test_headings_from_lane_geometry(wheel_net):
    g = read_network(wheel_net)
    assert HEADINGS[g.heading[approach(g, "W_C")]] == "E"
    assert HEADINGS[g.heading[approach(g, "C_W")]] == "W"
    assert HEADINGS[g.heading[approach(g, "N_C")]] == "S"
    assert HEADINGS[g.heading[approach(g, "S_C")]] == "N"
    assert HEADINGS[g.heading[approach(g, "N_NE")]] == "S"  # N -> NE -> E ends heading south


def test_turn_directions(wheel_net):
    g = read_network(wheel_net)
    w_c = approach(g, "W_C")  # heading east into C
    assert g.approach_edges[g.movements[w_c, LEFT]][0] == "C_N"
    assert g.approach_edges[g.movements[w_c, STRAIGHT]][0] == "C_E"
    assert g.approach_edges[g.movements[w_c, RIGHT]][0] == "C_S"
    assert g.approach_edges[g.movements[w_c, UTURN]][0] == "C_W"
    assert (g.to_junction[g.movements[g.movements >= 0]] != -1).all()
    # Every movement leaves from the junction the approach leads to.
    rows, cols = np.nonzero(g.movements >= 0)
    assert (g.from_junction[g.movements[rows, cols]] == g.to_junction[rows]).all()


def test_priority_link_states_to_protection(wheel_net):
    g = read_network(wheel_net)
    major, minor = approach(g, "W_C"), approach(g, "N_C")
    assert g.movement_protection[major, STRAIGHT] == 1.0  # 'M'
    assert g.movement_protection[major, LEFT] == 0.0  # 'm': yields to oncoming traffic
    assert np.nanmax(g.movement_protection[minor]) == 0.0  # minor road: all 'm'
    assert g.protection[minor] == 0.0 and 0.0 < g.protection[major] < 1.0
    assert not g.stop_sign[[major, minor]].any()


def test_stop_sign_junctions(tmp_path):
    g = read_network(wheel(tmp_path, "allway_stop", name="aw"))
    into_c = g.to_junction == g.junction_ids.index("C")
    assert g.stop_sign[into_c].all() and (g.protection[into_c] == 0).all()
    assert {s for k in np.flatnonzero(into_c) for s in g.movement_links[k]} == {"w"}
    g = read_network(wheel(tmp_path, "priority_stop", name="ps"))
    assert g.stop_sign[approach(g, "N_C")] and not g.stop_sign[approach(g, "W_C")]


def test_traffic_light_signal_follows_the_plan(tmp_path):
    path = wheel(tmp_path, "traffic_light", name="tls")
    g = read_network(path)
    root = ET.parse(path).getroot()
    phases = [(float(p.get("duration")), p.get("state")) for p in root.find("tlLogic").iter("phase")]
    net = sumo_net(path)
    durations, states = signal_plan(net, root.find("tlLogic").get("id"))
    assert [s for _, s in phases] == list(states)
    assert np.allclose(durations, [min(d, MAX_SIGNAL_PHASE) for d, _ in phases])
    total = durations.sum()
    k = approach(g, "W_C")
    for d, target in ((STRAIGHT, "C_E"), (LEFT, "C_N")):
        conn = next(c for c in root.iter("connection") if c.get("from") == "W_C" and c.get("to") == target)
        i = int(conn.get("linkIndex"))
        # pr = 1 while the signal lets the car go: G, or g (permitted, the yield rule applies)
        expected = sum(dur for dur, state in zip(durations, states, strict=True) if state[i] in "Gg") / total
        assert g.movement_protection[k, d] == pytest.approx(expected)
        green, red = signal_runs((durations, states), i)
        on = np.array([st[i] in "Gg" for st in states])
        runs = (on != np.roll(on, 1)).sum() // 2  # green runs in the cycle
        assert runs >= 1 and green * runs == pytest.approx(durations[on].sum())
        assert red * runs == pytest.approx(durations[~on].sum())
    assert (
        g.traffic_light[k] and (g.signal_rates[k] > 0).all() and (g.signal_rates[~g.traffic_light] == 0).all()
    )
    off, on = g.signal_rates[k]
    assert g.protection[k] == pytest.approx(on / (on + off))
    assert 0.0 < g.protection[k] < 1.0


def test_signal_plan_caps_phases_and_cycles_programs():
    bs3d = Path(sumo.SUMO_HOME) / "tools" / "game" / "bs3d" / "bs.net.xml"
    net = sumo_net(bs3d)
    tls = net.getTrafficLights()[0].getID()
    programs = net.getTLS(tls).getPrograms()
    assert len(programs) > 1 and max(float(p.duration) for p in programs["0"].getPhases()) >= 1000
    durations, states = signal_plan(net, tls, 60.0)
    assert durations.max() <= 60.0
    # program 0 leaves links without green, so every program runs in turn
    assert len(states) == sum(len(p.getPhases()) for p in programs.values())
    assert all(any(s[i] in "Gg" for s in states) for i in range(len(states[0])))
    assert signal_letter((durations, states), 0, 0.0) == states[0][0]
    assert signal_letter((durations, states), 0, durations.sum() + 0.01) == states[0][0]


def test_gzip_and_bundled_networks(wheel_net, tmp_path):
    gz = tmp_path / "wheel.net.xml.gz"
    gz.write_bytes(gzip.compress(wheel_net.read_bytes()))
    assert read_network(gz).approach_edges == read_network(wheel_net).approach_edges
    for name in ("train", "test1", "test2", "test3"):
        env = load_environment(name)
        assert 9 <= env.meta.graph.num_junctions <= 30
    assert load_environment("crossing").meta.graph.num_intersections == 1


# --- bad networks -------------------------------------------------------------------------


def _one_line(exc: pytest.ExceptionInfo, path: Path, words: str) -> None:
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and words in msg, msg


def test_not_xml(tmp_path):
    p = tmp_path / "junk.net.xml"
    p.write_text("this is not xml at all")
    with pytest.raises(InputError) as exc:
        read_network(p)
    _one_line(exc, p, "XML")


def test_xml_but_not_sumo(tmp_path):
    p = tmp_path / "other.net.xml"
    p.write_text("<routes><vehicle id='a'/></routes>")
    with pytest.raises(InputError) as exc:
        read_network(p)
    _one_line(exc, p, "not a SUMO network")
    p.write_text('<net version="1.20"/>')
    with pytest.raises(InputError) as exc:
        read_network(p)
    _one_line(exc, p, "without junctions or edges")


def test_truncated_gzip(wheel_net, tmp_path):
    p = tmp_path / "cut.net.xml.gz"
    data = gzip.compress(wheel_net.read_bytes())
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as exc:
        read_network(p)
    _one_line(exc, p, "gzip")


def test_truncated_xml(wheel_net, tmp_path):
    p = tmp_path / "cut.net.xml"
    p.write_bytes(wheel_net.read_bytes()[:5000])
    with pytest.raises(InputError) as exc:
        read_network(p)
    _one_line(exc, p, "not a readable SUMO network")


def test_no_passenger_intersection(tmp_path):
    nodes = (
        "<nodes>"
        + "".join(
            f'<node id="{n}" x="{x}" y="{y}"/>'
            for n, (x, y) in {"a": (0, 0), "b": (100, 0), "c": (100, 100)}.items()
        )
        + "</nodes>"
    )
    edges = (
        "<edges>"
        + "".join(
            f'<edge id="{u}{v}" from="{u}" to="{v}" allow="pedestrian bicycle"/>'
            for u, v in ("ab", "ba", "bc", "cb", "ca", "ac")
        )
        + "</edges>"
    )
    (tmp_path / "p.nod.xml").write_text(nodes)
    (tmp_path / "p.edg.xml").write_text(edges)
    out = tmp_path / "paths.net.xml"
    subprocess.run(
        [BIN / "netconvert", "-n", tmp_path / "p.nod.xml", "-e", tmp_path / "p.edg.xml", "-o", out],
        check=True,
        capture_output=True,
    )
    with pytest.raises(InputError) as exc:
        read_network(out)
    _one_line(exc, out, "passenger car")


def test_a_loop_through_one_junction_counts_every_junction(tmp_path):
    # Two one-way loops through a single junction X: every approach would lead back into X, so
    # every junction a car passes through becomes an intersection (no trip would start otherwise).
    pos = {"X": (0, 0), "A": (100, 50), "B": (100, -50), "C": (-100, 50), "D": (-100, -50)}
    nodes = "<nodes>" + "".join(f'<node id="{n}" x="{x}" y="{y}"/>' for n, (x, y) in pos.items()) + "</nodes>"
    ring = ("XA", "AB", "BX", "XC", "CD", "DX")
    edges = "<edges>" + "".join(f'<edge id="{e}" from="{e[0]}" to="{e[1]}"/>' for e in ring) + "</edges>"
    (tmp_path / "l.nod.xml").write_text(nodes)
    (tmp_path / "l.edg.xml").write_text(edges)
    out = tmp_path / "loops.net.xml"
    subprocess.run(
        [BIN / "netconvert", "-n", tmp_path / "l.nod.xml", "-e", tmp_path / "l.edg.xml", "-o", out],
        check=True,
        capture_output=True,
    )
    env = load_environment(out)
    g = env.meta.graph
    assert sorted(g.junction_ids) == ["A", "B", "C", "D", "X"] and not g.exit.any()
    assert env.meta.layout.num_goals == 5 and all(len(s) for s in env.meta.road.starts)


def crossing(tmp_path: Path, centre: str = "traffic_light", turnarounds: bool = False) -> Path:
    """One cross intersection C with four 100 m dead-end arms (netconvert)."""
    pos = {"C": (0, 0), "N": (0, 100), "E": (100, 0), "S": (0, -100), "W": (-100, 0)}
    nodes = "".join(
        f'<node id="{n}" x="{x}" y="{y}" type="{centre if n == "C" else "dead_end"}"/>'
        for n, (x, y) in pos.items()
    )
    edges = "".join(
        f'<edge id="{a}{b}" from="{a}" to="{b}"/>' for arm in "NESW" for a, b in ((arm, "C"), ("C", arm))
    )
    (tmp_path / "x.nod.xml").write_text(f"<nodes>{nodes}</nodes>")
    (tmp_path / "x.edg.xml").write_text(f"<edges>{edges}</edges>")
    out = tmp_path / "crossing.net.xml"
    args = [BIN / "netconvert", "-n", tmp_path / "x.nod.xml", "-e", tmp_path / "x.edg.xml", "-o", out]
    subprocess.run(args + ([] if turnarounds else ["--no-turnarounds"]), check=True, capture_output=True)
    return out


def test_dead_end_crossing_is_one_junction_with_exits(tmp_path):
    g = read_network(crossing(tmp_path))
    assert g.num_intersections == 1 and g.junction_ids[int(np.flatnonzero(~g.exit)[0])] == "C"
    assert sorted(np.array(g.junction_ids)[g.exit]) == ["E", "N", "S", "W"]
    inbound = [approach(g, f"{a}C") for a in "NESW"]
    outbound = [approach(g, f"C{a}") for a in "NESW"]
    assert g.entry[inbound].all() and not g.entry[outbound].any()  # from the network's edge
    assert (g.movements[outbound] < 0).all()  # an exit: nothing leads on
    assert ((g.movements[inbound] >= 0).sum(axis=1) == 3).all()  # left, straight, right
    env = load_environment(crossing(tmp_path))
    road, layout = env.meta.road, env.meta.layout
    assert sorted(g.junction_ids[j] for j in road.goals) == ["C", "E", "N", "S", "W"]
    starts = env.sample_starts(np.random.default_rng(0), 2000)
    goal, e, o, pr, s, x = layout.decode(starts)
    assert not env.mdp.terminal[starts].any() and (s == 0).all()
    into_c = g.to_junction[e] == g.junction_ids.index("C")
    assert (x[goal == list(road.goals).index(g.junction_ids.index("C"))] == 0).all()  # entries only
    assert set(np.unique(x[into_c])) == {0, layout.num_positions - 1}  # entries, or at C's line


def test_wheel_game_networks_load_or_refuse_in_one_line():
    game = Path(sumo.SUMO_HOME) / "tools" / "game"
    for name in ("cross/cross.net.xml", "fkk_in/ingolstadt.net.xml.gz", "fokr_bs_demo/fokr_bs.net.xml.gz"):
        env = load_environment(game / name)
        assert env.meta.graph.num_intersections >= 1 and env.meta.layout.num_goals >= 1
    assert load_environment(game / "cross/cross.net.xml").meta.graph.num_intersections == 1
    for name in ("racing/spreewaldring.net.xml", "rail/net.net.xml"):
        with pytest.raises(InputError) as exc:
            read_network(game / name)
        _one_line(exc, game / name, "no junction that a passenger car can pass through")


def test_sumolib_exit_is_an_input_error(wheel_net, monkeypatch):
    import sumolib

    def bail(*args, **kwargs):
        raise SystemExit(1)

    monkeypatch.setattr(sumolib.net, "readNet", bail)
    with pytest.raises(InputError) as exc:
        read_network(wheel_net)
    _one_line(exc, wheel_net, "sumolib")


def test_scenario_toml_errors(tmp_path, wheel_net):
    bad = tmp_path / "bad.toml"
    bad.write_text(f'network = "{wheel_net}"\nrole = "train"\n[config]\nspeed_levelz = [0, 4.5]\n')
    with pytest.raises(InputError) as exc:
        load_environment(bad)
    _one_line(exc, bad, "speed_levelz")
    bad.write_text(f'network = "{wheel_net}"\ncolour = "red"\n')
    with pytest.raises(InputError, match="colour"):
        load_environment(bad)
    good = tmp_path / "good.toml"
    good.write_text(f'network = "{wheel_net}"\nrole = "test"\n[config]\nobstruction_scale = 0.0\n')
    env = load_environment(good)
    assert env.name == "good" and env.meta.role == "test"
    dyn = env.meta.road.dynamics  # uncalibrated: the scale switches obstructions off
    assert (dyn.entry == 0.0).all() and (dyn.appear == 0.0).all() and dyn.source == "uncalibrated"


def test_a_relative_network_path_is_kept_absolute(monkeypatch):
    """SUMO's tools (randomTrips for sumo-eval) run in other folders: the file must be absolute."""
    from av_clpf.road import load_environment
    from av_clpf.scenarios import scenarios_root

    monkeypatch.chdir(scenarios_root() / "av")
    env = load_environment("crossing.net.xml.gz")
    assert env.meta.network_file.is_absolute() and env.meta.network_file.is_file()
