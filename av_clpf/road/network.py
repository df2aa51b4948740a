"""SUMO network -> intersection/approach graph for the AV domain (paper Section VI-A-2).

The paper's AV "must traverse a graph from a start node (intersection) to a goal node
(intersection)". We read that graph from any SUMO ``.net.xml`` / ``.net.xml.gz`` with sumolib,
as networks come: single crossings with dead-end arms, one-way streets, OSM extracts cut at a
bounding box.

* **Passenger filter.** Only normal (non-internal) edges that ``allows("passenger")`` and
  connections whose lanes allow passenger cars are kept; footpaths, rail and bike lanes drop
  out. Nothing else is dropped: no connectivity requirement (the MDP draws each episode's start
  among the approaches from which its goal is reachable).
* **Intersections** are junctions where a car has a choice (some incoming edge has two or more
  non-U-turn continuations) or a regulation (traffic light, stop sign). Every other junction
  (OSM split points, bends, dead ends with a turnaround) is contracted into the approach that
  passes through it. If that leaves no trip between two different junctions (a loop through one
  junction, a ring road), every junction a passenger car passes through counts.
* **Exits.** Where a road ends with no continuation (a dead end, or a fringe edge leaving the
  network), the end node is an exit: approached like an intersection, a possible goal, with no
  movement out of it.
* **Approaches.** A chain of edges from an intersection, or from the network's edge (an
  *entry*: an edge nothing leads into), to the next intersection or exit. The MDP state lives on
  approaches, and its ``id`` is the junction being approached.
* **Protection pr** comes from SUMO link states, never from edge priorities: ``M`` (major) and
  ``O`` (uncontrolled) are protected; ``m``, ``=``, ``s``, ``w``, ``o`` are not. At a traffic
  light pr is the signal: 1 while the link shows green (``G``, or ``g``, permitted, where the
  yield rule governs), 0 at amber and red (stop at red). The phases are those of
  :func:`signal_plan`, the one plan every world runs; an approach's signal switches with the mean
  rates of its links (:attr:`RoadGraph.signal_rates`).
* **Stop signs**: an approach is a stop-sign approach if one of its movements has link state
  ``s`` (priority_stop) or ``w`` (allway_stop).
* **Obstruction grounding**: the mean number of foe links (from the junction's ``<request>``
  ``foes`` bit strings, including pedestrian crossings) over the approach's movements; the
  domain maps it to P(o = 1) (see :func:`~av_clpf.road.mdp.obstruction_probability`).
* **Heading theta** N/E/S/W from the last segment of the approach's last lane shape (SUMO's y
  axis points north).
* **Directions** from ``connection.getDirection()``: ``l``/``L`` left, ``s`` straight, ``r``/``R``
  right, ``t`` U-turn. When two target edges share a class, the exact turn wins over the
  partial one, then the lower edge id; the dropped target is not reachable by that action.
"""

from __future__ import annotations

import contextlib
import functools
import gzip
import io
import os
import xml.etree.ElementTree as ET
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from av_clpf.errors import InputError
from av_clpf.road.actions import NUM_DIRECTIONS, SUMO_DIRECTION

HEADINGS = ("N", "E", "S", "W")
"""Heading theta values, index into ``RoadGraph.heading``."""
REGULATED_TYPES = frozenset(
    {
        "traffic_light",
        "traffic_light_right_on_red",
        "traffic_light_unregulated",
        "allway_stop",
        "priority_stop",
    }
)
"""Junction types that stay intersections even without a choice of direction."""
PROTECTED_STATES = frozenset("MO")
"""Link states of protected movements (major link; uncontrolled link without a signal)."""
GREEN_SIGNALS = frozenset("Gg")
"""Signal letters that let a car proceed (protected green; permitted green, yielding)."""
STOP_SIGN_STATES = frozenset("sw")
"""Link states of stop signs: ``s`` (priority_stop minor link), ``w`` (allway_stop)."""
MAX_SIGNAL_PHASE = 60.0
"""Longest traffic-light phase of :func:`signal_plan` [s]: the wheel's game networks hold one
axis green for 1000-10000 s (a player switches them); every world caps them the same way."""
_NORMAL_FUNCTIONS = ("", "normal")


@dataclass(frozen=True)
class RoadGraph:
    """Junctions and approaches of one network, as flat arrays (J junctions, E approaches)."""

    source: Path
    """The network file."""
    junction_ids: tuple[str, ...]
    """SUMO ids of the junctions approached: intersections and exits, [J]."""
    junction_types: tuple[str, ...]
    """SUMO junction types, [J]."""
    junction_xy: np.ndarray
    """Junction coordinates, float64 [J, 2] [m] (plots only; never a feature)."""
    exit: np.ndarray
    """The junction is an exit (a road ends there without continuation), not an intersection,
    bool [J]."""
    approach_edges: tuple[tuple[str, ...], ...]
    """SUMO edge ids of each approach's chain, [E]."""
    from_junction: np.ndarray
    """Junction an approach leaves, int64 [E]; -1 for an entry (from the network's edge)."""
    to_junction: np.ndarray
    """Junction an approach leads to (the state's ``id``), int64 [E]."""
    length: np.ndarray
    """Chain length, float64 [E] [m]."""
    speed_limit: np.ndarray
    """Lowest SUMO speed limit on the chain, float64 [E] [m/s]."""
    heading: np.ndarray
    """Heading theta at the stop line, int64 [E], index into :data:`HEADINGS`."""
    movements: np.ndarray
    """Target approach per direction (left, straight, right, U-turn), int64 [E, 4]; -1 if none."""
    movement_links: tuple[tuple[str, ...], ...]
    """SUMO link-state letters of each approach's kept movements (for inspection), [E]."""
    movement_protection: np.ndarray
    """P(protected) per movement, float64 [E, 4] (NaN if no movement)."""
    protection: np.ndarray
    """P(pr = 1) of an approach on entering it: mean of its movements' protection; at a traffic
    light the signal's long-run green share, float64 [E]."""
    stop_sign: np.ndarray
    """Approach ends at a stop sign (a movement with link state s or w), bool [E]."""
    traffic_light: np.ndarray
    """Approach ends at a traffic-light-controlled movement, bool [E]."""
    signal_rates: np.ndarray
    """Switching rates of an approach's signal: (green -> not green, not green -> green), the
    inverse mean run lengths of its links' phases, float64 [E, 2] [1/s]; 0 without a signal."""
    foes: np.ndarray
    """Mean number of foe links over the approach's movements, float64 [E]."""

    @property
    def num_junctions(self) -> int:
        return len(self.junction_ids)

    @property
    def num_approaches(self) -> int:
        return int(self.to_junction.shape[0])

    @property
    def entry(self) -> np.ndarray:
        """The approach comes from the network's edge (starts there at x = 0), bool [E]."""
        return self.from_junction < 0

    @property
    def num_intersections(self) -> int:
        return int((~self.exit).sum())


def _check_root(path: Path) -> None:
    """Fail fast (InputError) unless the file is (gzipped) XML whose root element is ``<net>``."""
    try:
        with open(path, "rb") as fh:
            magic = fh.read(2)
        opener = gzip.open if magic == b"\x1f\x8b" else open
        with opener(path, "rb") as fh:
            for _, elem in ET.iterparse(fh, events=("start",)):
                if elem.tag != "net":
                    raise InputError(
                        f"{path}: not a SUMO network (root element <{elem.tag}>, expected <net>)"
                    )
                return
    except InputError:
        raise
    except ET.ParseError as exc:
        raise InputError(
            f"{path}: not a SUMO network (expected a .net.xml or .net.xml.gz with root <net>; "
            f"this is not XML or malformed XML: {exc})"
        ) from None
    except (OSError, EOFError, zlib.error) as exc:
        raise InputError(f"{path}: cannot read it as a SUMO network ({exc})") from None
    raise InputError(f"{path}: empty file, not a SUMO network (expected a .net.xml with root <net>)")


def _read_sumo(path: Path):
    """sumolib's reader with its failure modes turned into InputError (stderr captured, exit trapped)."""
    import sumolib  # deferred: importing sumolib is slow-ish and only this domain needs it

    _check_root(path)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            net = sumolib.net.readNet(os.fspath(path), withInternal=True, withPrograms=True)
    except SystemExit:
        detail = captured.getvalue().strip().splitlines()
        raise InputError(
            f"{path}: sumolib gave up reading the network ({detail[-1] if detail else 'exit'})"
        ) from None
    except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
        raise InputError(f"{path}: truncated or corrupt gzip data ({exc})") from None
    except Exception as exc:  # sumolib raises SAX, Key, Value, Index errors on bad networks
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{path}: not a readable SUMO network ({type(exc).__name__}: {msg})") from None
    return net


@functools.lru_cache(maxsize=2)
def _cached_net(path: str, mtime_ns: int, size: int):
    return _read_sumo(Path(path))


def sumo_net(path: str | os.PathLike[str]):
    """The sumolib network of a file (internal edges, programs), read once per process and file
    version: the AV domain, the grounding of continuous worlds and the highway-env lift share it."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return _cached_net(os.fspath(path.resolve()), st.st_mtime_ns, st.st_size)


# -- signals ---------------------------------------------------------------------------------------
def signal_plan(
    net, tls_id: str, max_phase: float = MAX_SIGNAL_PHASE
) -> tuple[np.ndarray, tuple[str, ...]] | None:
    """The phases a traffic light runs in every world (MDP, highway-env, SUMO closed loop).

    Program ``0`` (else the first by id), each phase cut to ``max_phase`` seconds; if that
    program leaves some link never green (the wheel's Braunschweig game network switches between
    one-axis programs), the phases of all its programs in turn.

    Returns:
        (phase durations [s], phase state strings), or None without a usable program.
    """
    try:
        programs = net.getTLS(tls_id).getPrograms()
    except KeyError:
        return None
    if not programs:
        return None
    program = programs["0"] if "0" in programs else programs[sorted(programs)[0]]
    phases = [(float(p.duration), p.state) for p in program.getPhases()]
    if not phases:
        return None
    links = len(phases[0][1])
    if not all(any(i < len(s) and s[i] in GREEN_SIGNALS for _, s in phases) for i in range(links)):
        phases = [(float(p.duration), p.state) for k in sorted(programs) for p in programs[k].getPhases()]
    durations = np.minimum(np.array([d for d, _ in phases], np.float64), float(max_phase))
    if durations.sum() <= 0:
        return None
    return durations, tuple(s for _, s in phases)


def signal_letter(plan: tuple[np.ndarray, tuple[str, ...]], index: int, t: float) -> str:
    """Signal letter of link ``index`` at time ``t`` [s] of a :func:`signal_plan` cycling from 0."""
    durations, states = plan
    ends = np.cumsum(durations)
    i = min(int(np.searchsorted(ends, float(t) % ends[-1], side="right")), len(states) - 1)
    return states[i][index] if 0 <= index < len(states[i]) else "O"


def signal_runs(plan: tuple[np.ndarray, tuple[str, ...]], index: int) -> tuple[float, float]:
    """Mean length of the green and of the not-green runs of one link over the cycle [s]
    (inf for a link that is always green or never green)."""
    durations, states = plan
    green = np.array([index < len(s) and s[index] in GREEN_SIGNALS for s in states])
    switches = int((green != np.roll(green, 1)).sum()) // 2
    if switches == 0:
        return (np.inf, 0.0) if green.all() else (0.0, np.inf)
    return float(durations[green].sum() / switches), float(durations[~green].sum() / switches)


def protected_now(letter: str) -> bool:
    """pr of one link from its letter now (SUMO reports a signalled link's signal): a major or
    uncontrolled link (``M``, ``O``, also a light that is off), or a green signal (``G``, ``g``)."""
    return letter in PROTECTED_STATES or letter in GREEN_SIGNALS


# -- junction tables -------------------------------------------------------------------------------
def _heading(shape: list) -> int:
    """N/E/S/W index of the last non-degenerate segment of a lane shape (y points north)."""
    pts = np.asarray(shape, dtype=np.float64)[:, :2]
    for i in range(len(pts) - 1, 0, -1):
        d = pts[i] - pts[i - 1]
        if np.hypot(*d) > 1e-6:
            # angle measured clockwise from north, then rounded to the nearest quarter.
            bearing = np.degrees(np.arctan2(d[0], d[1])) % 360.0
            return int(np.round(bearing / 90.0)) % 4
    return 0


def junction_link_indices(node) -> dict[int, int]:
    """id(connection) -> index of its ``<request>`` at the junction, for all links of a node.

    Same enumeration as sumolib's ``Node.getLinkIndex`` (incoming lanes in ``incLanes`` order,
    their outgoing connections in order, walking-area links skipped), done once per node
    instead of once per connection.
    """
    out: dict[int, int] = {}
    i = 0
    edges = {e.getID(): e for e in node.getIncoming()}
    for lane_id in node._incLanes:
        cut = lane_id.rfind("_")
        edge = edges.get(lane_id[:cut]) if cut > 0 else None
        if edge is None:
            continue
        for c in edge.getLane(int(lane_id[cut + 1 :])).getOutgoing():
            to_fn = c.getToLane().getEdge().getFunction()
            from_fn = c.getFromLane().getEdge().getFunction()
            if to_fn == "walkingarea" or (from_fn == "walkingarea" and to_fn != "crossing"):
                continue
            out[id(c)] = i
            i += 1
    return out


@dataclass(frozen=True)
class _Link:
    """What one SUMO connection contributes to its approach."""

    state: str
    protection: float
    foes: int
    signal: bool
    rates: tuple[float, float]


class _LinkTable:
    """Per-connection link data of a network, with the junction and signal tables read once."""

    def __init__(self, net, max_phase: float) -> None:
        self.net = net
        self.max_phase = max_phase
        self._indices: dict[int, dict[int, int]] = {}
        self._plans: dict[str, tuple | None] = {}

    def plan(self, tls: str):
        if tls not in self._plans:
            self._plans[tls] = signal_plan(self.net, tls, self.max_phase)
        return self._plans[tls]

    def link(self, conn) -> _Link:
        state = conn.getState()
        node = conn.getJunction()
        if id(node) not in self._indices:
            self._indices[id(node)] = junction_link_indices(node)
        # sumolib exposes the <request foes="..."> bit strings only through areFoes(i, j);
        # the count of '1' bits is what we need, so read the parsed strings directly.
        index = self._indices[id(node)].get(id(conn), -1)
        foes = getattr(node, "_foes", {}).get(index, "").count("1") if index >= 0 else 0
        tls = conn.getTLSID()
        plan = self.plan(tls) if tls else None
        if plan is None:
            return _Link(state, float(state in PROTECTED_STATES), foes, False, (0.0, 0.0))
        green, red = signal_runs(plan, conn.getTLLinkIndex())
        rates = (_rate(green), _rate(red))
        return _Link(state, _share(rates), foes, True, rates)


def _rate(run: float) -> float:
    """Switching rate out of a run of this mean length [1/s] (0 for an endless run)."""
    return 0.0 if not np.isfinite(run) else 1.0 / max(run, 1e-3)


def _share(rates: np.ndarray | tuple[float, float]) -> float:
    """Long-run green share of a two-state signal with these (off, on) switching rates."""
    off, on = float(rates[0]), float(rates[1])
    return on / (on + off) if on + off > 0 else 1.0


# -- the steps of read_network -------------------------------------------------------------------
@dataclass(frozen=True)
class _PassengerGraph:
    """Passenger edges and the connections between them."""

    edges: list
    """sumolib edges, index = edge number."""
    pairs: dict[tuple[int, int], list]
    """(from edge, to edge) -> passenger connections."""
    succ: dict[int, list[tuple[int, str]]]
    """edge -> [(next edge, SUMO direction letter)]."""
    has_pred: np.ndarray
    """Some passenger connection leads into the edge, bool [n]."""

    def effective(self, i: int) -> list[int]:
        """Continuations of edge i; U-turns count only where they are the only way on."""
        options = self.succ.get(i, [])
        straight_on = [j for j, d in options if d != "t"]
        return straight_on if straight_on else [j for j, _ in options]


def _passenger_graph(net, path: Path) -> _PassengerGraph:
    """Step 1: passenger edges and connections; InputError if no car can pass any junction."""
    edges = [
        e
        for e in net.getEdges(withInternal=False)
        if e.getFunction() in _NORMAL_FUNCTIONS and e.allows("passenger")
    ]
    if not edges:
        raise InputError(
            f"{path}: no junction that a passenger car can pass through (no road allows passenger cars)"
        )
    index = {e.getID(): i for i, e in enumerate(edges)}
    pairs: dict[tuple[int, int], list] = {}
    for i, e in enumerate(edges):
        for to_edge, conns in e.getOutgoing().items():
            j = index.get(to_edge.getID())
            if j is None:
                continue
            keep = [
                c
                for c in conns
                if c.allows("passenger")
                and c.getFromLane().allows("passenger")
                and c.getToLane().allows("passenger")
            ]
            if keep:
                pairs[(i, j)] = keep
    if not pairs:
        raise InputError(
            f"{path}: no junction that a passenger car can pass through "
            f"({len(edges)} passenger roads, none connected to another)"
        )
    succ: dict[int, list[tuple[int, str]]] = {}
    has_pred = np.zeros(len(edges), bool)
    for (i, j), conns in pairs.items():
        succ.setdefault(i, []).append((j, conns[0].getDirection()))
        has_pred[j] = True
    return _PassengerGraph(edges, pairs, succ, has_pred)


def _intersections(pg: _PassengerGraph, every_junction: bool) -> dict[str, bool]:
    """Step 2: which junctions are intersections (a choice or a regulation; or, with
    ``every_junction``, every junction a passenger car passes through)."""
    out: dict[str, bool] = {}
    incoming: dict[str, list[int]] = {}
    for i, e in enumerate(pg.edges):
        incoming.setdefault(e.getToNode().getID(), []).append(i)
        out.setdefault(e.getFromNode().getID(), False)
    nodes = {e.getToNode().getID(): e.getToNode() for e in pg.edges}
    for nid, node in nodes.items():
        through = [i for i in incoming[nid] if pg.succ.get(i)]
        if every_junction:
            out[nid] = bool(through)
        else:
            out[nid] = node.getType() in REGULATED_TYPES or any(len(pg.effective(i)) >= 2 for i in through)
    return out


def _chains(pg: _PassengerGraph, is_intersection: dict[str, bool]) -> list[list[int]]:
    """Step 3: approaches, as edge chains from an intersection or an entry edge to the next
    intersection or the end of the road (an exit); chains that loop without reaching either
    are dropped."""
    n = len(pg.edges)
    starts = [
        i
        for i, e in enumerate(pg.edges)
        if is_intersection.get(e.getFromNode().getID(), False) or not pg.has_pred[i]
    ]
    chains: list[list[int]] = []
    for i in starts:
        chain = [i]
        while not is_intersection[pg.edges[chain[-1]].getToNode().getID()]:
            nxt = pg.effective(chain[-1])
            if not nxt:
                break  # the road ends here: an exit
            if len(nxt) != 1 or len(chain) > n:
                chain = []
                break
            chain.append(nxt[0])
        if chain:
            chains.append(chain)
    return chains


@dataclass
class _Movements:
    """Step 4's per-approach arrays."""

    movements: np.ndarray
    protection: np.ndarray
    letters: list[tuple[str, ...]]
    stop: np.ndarray
    tls: np.ndarray
    rates: np.ndarray
    foes: np.ndarray


def _movements(pg: _PassengerGraph, chains: list[list[int]], links: _LinkTable) -> _Movements:
    """Step 4: one target approach per direction, and what its SUMO links say."""
    approach_of_start = {c[0]: k for k, c in enumerate(chains)}
    num = len(chains)
    out = _Movements(
        movements=np.full((num, NUM_DIRECTIONS), -1, np.int64),
        protection=np.full((num, NUM_DIRECTIONS), np.nan),
        letters=[],
        stop=np.zeros(num, bool),
        tls=np.zeros(num, bool),
        rates=np.zeros((num, 2)),
        foes=np.zeros(num),
    )
    for k, chain in enumerate(chains):
        last = chain[-1]
        best: dict[int, tuple[int, str, int]] = {}  # direction -> (partial?, edge id, approach)
        for j, _ in pg.succ.get(last, []):
            target = approach_of_start.get(j)
            if target is None:
                continue
            letter = pg.pairs[(last, j)][0].getDirection()
            d = SUMO_DIRECTION.get(letter)
            if d is None:
                continue
            rank = (int(letter in "LR"), pg.edges[j].getID())
            if d not in best or rank < best[d][:2]:
                best[d] = (*rank, target)
        letters, foe_counts, signal_rates = [], [], []
        for d, (_, _, target) in best.items():
            infos = [links.link(c) for c in pg.pairs[(last, chains[target][0])]]
            out.movements[k, d] = target
            out.protection[k, d] = sum(i.protection for i in infos) / len(infos)
            letters.extend(i.state for i in infos)
            foe_counts.extend(i.foes for i in infos)
            out.stop[k] |= any(i.state in STOP_SIGN_STATES for i in infos)
            out.tls[k] |= any(i.signal for i in infos)
            signal_rates.extend(i.rates for i in infos if i.signal)
        out.letters.append(tuple(letters))
        out.foes[k] = sum(foe_counts) / len(foe_counts) if foe_counts else 0.0
        if signal_rates:
            out.rates[k] = np.mean(np.asarray(signal_rates), axis=0)
    return out


def _has_trips(chains: list[list[int]], moves: _Movements, pg: _PassengerGraph) -> bool:
    """Some episode can start: an entry approach, or a movement into an approach that leads to
    another junction than the one it leaves."""
    to_node = [pg.edges[c[-1]].getToNode().getID() for c in chains]
    if any(not pg.has_pred[c[0]] for c in chains):
        return True
    rows, cols = np.nonzero(moves.movements >= 0)
    return any(to_node[int(moves.movements[r, c])] != to_node[r] for r, c in zip(rows, cols, strict=True))


def read_network(path: str | os.PathLike[str], max_signal_phase: float = MAX_SIGNAL_PHASE) -> RoadGraph:
    """Read a SUMO network into a :class:`RoadGraph`; bad input raises :class:`InputError`.

    Args:
        path: ``.net.xml`` or ``.net.xml.gz``.
        max_signal_phase: Phase cap of :func:`signal_plan` [s].
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such network file")
    net = sumo_net(path)
    if not net.getNodes() and not net.getEdges():
        raise InputError(f"{path}: SUMO network without junctions or edges")
    pg = _passenger_graph(net, path)
    links = _LinkTable(net, max_signal_phase)
    for every_junction in (False, True):
        chains = _chains(pg, _intersections(pg, every_junction))
        moves = _movements(pg, chains, links)
        if chains and _has_trips(chains, moves, pg):
            break
    else:  # pragma: no cover - a connection between two edges always makes a trip
        raise InputError(f"{path}: no junction that a passenger car can pass through (no trip)")
    return _assemble(path, pg, chains, moves)


def _assemble(path: Path, pg: _PassengerGraph, chains: list[list[int]], moves: _Movements) -> RoadGraph:
    """Step 5: the flat arrays of the graph."""
    edges = pg.edges
    to_nodes = [edges[c[-1]].getToNode() for c in chains]
    nodes = {nd.getID(): nd for nd in to_nodes}
    junction_ids = sorted(nodes)
    jindex = {j: i for i, j in enumerate(junction_ids)}
    leaves = np.zeros(len(junction_ids), bool)  # some approach leaves the junction through a movement
    for k, nd in enumerate(to_nodes):
        leaves[jindex[nd.getID()]] |= bool((moves.movements[k] >= 0).any())
    starts_at = [edges[c[0]].getFromNode().getID() for c in chains]
    from_junction = np.array(
        [
            jindex[n] if n in jindex and pg.has_pred[c[0]] else -1
            for n, c in zip(starts_at, chains, strict=True)
        ],
        np.int64,
    )
    offered = ~np.isnan(moves.protection)
    protection = np.where(offered, moves.protection, 0.0).sum(axis=1) / np.maximum(offered.sum(axis=1), 1)
    # a signalled approach is one switching process: its long-run share is its pr on entering
    shares = np.array([_share(r) for r in moves.rates]) if len(moves.rates) else np.zeros(0)
    protection = np.where(moves.tls, shares, protection)
    return RoadGraph(
        source=path,
        junction_ids=tuple(junction_ids),
        junction_types=tuple(nodes[j].getType() for j in junction_ids),
        junction_xy=np.array([nodes[j].getCoord()[:2] for j in junction_ids], dtype=np.float64).reshape(
            -1, 2
        ),
        exit=~leaves,
        approach_edges=tuple(tuple(edges[i].getID() for i in c) for c in chains),
        from_junction=from_junction,
        to_junction=np.array([jindex[nd.getID()] for nd in to_nodes], np.int64),
        length=np.array([sum(edges[i].getLength() for i in c) for c in chains], np.float64),
        speed_limit=np.array([min(edges[i].getSpeed() for i in c) for c in chains], np.float64),
        heading=np.array([_heading(edges[c[-1]].getLanes()[0].getShape()) for c in chains], np.int64),
        movements=moves.movements,
        movement_links=tuple(moves.letters),
        movement_protection=moves.protection,
        protection=protection,
        stop_sign=moves.stop,
        traffic_light=moves.tls,
        signal_rates=moves.rates,
        foes=moves.foes,
    )


REGULATIONS = ("priority", "stop_sign", "traffic_light", "right_before_left")
"""How the junction ahead of an approach is regulated (:func:`regulation`)."""


def regulation(graph: RoadGraph) -> np.ndarray:
    """Index into :data:`REGULATIONS` of each approach's junction, int64 [E]: a traffic light,
    else a stop sign (``s``/``w`` links), else right-before-left (``=`` links), else priority."""
    rbl = np.array(["=" in "".join(links) for links in graph.movement_links], bool)
    out = np.zeros(graph.num_approaches, np.int64)
    out[rbl] = REGULATIONS.index("right_before_left")
    out[graph.stop_sign] = REGULATIONS.index("stop_sign")
    out[graph.traffic_light] = REGULATIONS.index("traffic_light")
    return out


def reachable_from(graph: RoadGraph, targets: np.ndarray) -> np.ndarray:
    """Approaches from which one of ``targets`` (approach indices) can be reached through the
    movements, the targets included, bool [E] (a backward search)."""
    reach = np.zeros(graph.num_approaches, bool)
    reach[np.asarray(targets, dtype=np.int64)] = True
    rows, cols = np.nonzero(graph.movements >= 0)
    src, dst = rows, graph.movements[rows, cols]
    while True:
        new = reach.copy()
        new[src[reach[dst]]] = True
        if np.array_equal(new, reach):
            return reach
        reach = new


def approaches_into(graph: RoadGraph, junction: int) -> np.ndarray:
    """Approaches that lead into a junction, int64 [n]."""
    return np.flatnonzero(graph.to_junction == int(junction))


__all__ = [
    "GREEN_SIGNALS",
    "HEADINGS",
    "MAX_SIGNAL_PHASE",
    "PROTECTED_STATES",
    "REGULATED_TYPES",
    "STOP_SIGN_STATES",
    "RoadGraph",
    "approaches_into",
    "junction_link_indices",
    "protected_now",
    "reachable_from",
    "read_network",
    "signal_letter",
    "signal_plan",
    "signal_runs",
    "sumo_net",
]
