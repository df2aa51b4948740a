"""SUMO network -> intersection/approach graph for the AV domain (paper Section VI-A-2).

The paper's AV "must traverse a graph from a start node (intersection) to a goal node
(intersection)". We read that graph from a SUMO ``.net.xml`` / ``.net.xml.gz`` with sumolib:

* **Passenger filter.** Only normal (non-internal) edges that ``allows("passenger")`` and
  connections whose lanes allow passenger cars are kept; footpaths, rail and bike lanes drop out.
  The largest strongly connected set of these edges is kept, so every goal is reachable from
  every start; smaller islands (and dead-end stubs without a turnaround) are dropped.
* **Intersections** are junctions where a car has a choice (some incoming edge has two or more
  non-U-turn continuations) or a regulation (traffic light, stop sign). Every other junction
  (OSM split points, bends, dead ends with a turnaround) is contracted into the approach that
  passes through it.
* **Approaches.** A chain of edges from one intersection to the next is an approach; the MDP
  state lives on approaches, and its ``id`` is the intersection being approached.
* **Protection pr** comes from SUMO link states, never from edge priorities: ``M`` (major) and
  ``O`` (uncontrolled) are protected; ``m``, ``=``, ``s``, ``w``, ``o`` are not. For a
  traffic-light link the probability of being protected is the fraction of the cycle (phase
  durations of the default program) in which the link shows ``G``. Because pr is a per-approach
  state variable, an approach's P(pr = 1) is the mean over its movements.
* **Stop signs**: an approach is a stop-sign approach if one of its movements has link state
  ``s`` (priority_stop) or ``w`` (allway_stop).
* **Obstruction grounding**: the mean number of foe links (from the junction's ``<request>``
  ``foes`` bit strings, including pedestrian crossings) over the approach's movements; the
  domain maps it to P(o = 1) (see :func:`obstruction_probability`).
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
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from av_clpf.errors import InputError
from av_clpf.road.discretize import SUMO_DIRECTION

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
STOP_STATES = frozenset("sw")
"""Link states of stop signs: ``s`` (priority_stop minor link), ``w`` (allway_stop)."""
_NORMAL_FUNCTIONS = ("", "normal")


@dataclass(frozen=True)
class RoadGraph:
    """Intersections and approaches of one network, as flat arrays (J intersections, E approaches)."""

    source: Path
    """The network file."""
    junction_ids: tuple[str, ...]
    """SUMO ids of the intersections, [J]."""
    junction_types: tuple[str, ...]
    """SUMO junction types, [J]."""
    junction_xy: np.ndarray
    """Junction coordinates, float64 [J, 2] [m] (plots only; never a feature)."""
    approach_edges: tuple[tuple[str, ...], ...]
    """SUMO edge ids of each approach's chain, [E]."""
    from_junction: np.ndarray
    """Intersection an approach leaves, int64 [E]."""
    to_junction: np.ndarray
    """Intersection an approach leads to (the state's ``id``), int64 [E]."""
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
    """P(pr = 1) of an approach: mean of its movements' protection, float64 [E]."""
    stop_sign: np.ndarray
    """Approach ends at a stop sign (a movement with link state s or w), bool [E]."""
    traffic_light: np.ndarray
    """Approach ends at a traffic-light-controlled movement, bool [E]."""
    foes: np.ndarray
    """Mean number of foe links over the approach's movements, float64 [E]."""

    @property
    def num_junctions(self) -> int:
        return len(self.junction_ids)

    @property
    def num_approaches(self) -> int:
        return int(self.to_junction.shape[0])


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
        raise InputError(f"{path}: not XML or malformed XML ({exc})") from None
    except (OSError, EOFError, zlib.error) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    raise InputError(f"{path}: empty file, not a SUMO network")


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


def _tls_green_fraction(net, tls_id: str, index: int) -> float | None:
    """Fraction of the default program's cycle in which link ``index`` shows protected green 'G'."""
    try:
        programs = net.getTLS(tls_id).getPrograms()
    except KeyError:
        return None
    if not programs:
        return None
    program = programs["0"] if "0" in programs else programs[sorted(programs)[0]]
    phases = program.getPhases()
    total = sum(float(p.duration) for p in phases)
    if total <= 0 or index < 0:
        return None
    green = sum(float(p.duration) for p in phases if index < len(p.state) and p.state[index] == "G")
    return green / total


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


def _junction_link_indices(node) -> dict[int, int]:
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


def _link_info(net, conn, link_index: dict[int, dict[int, int]]) -> tuple[str, float, int, bool]:
    """(state letter, P(protected), foe count, traffic light) of one SUMO connection."""
    state = conn.getState()
    prot: float | None = None
    tls = conn.getTLSID()
    if tls:
        prot = _tls_green_fraction(net, tls, conn.getTLLinkIndex())
    if prot is None:
        prot = 1.0 if state in PROTECTED_STATES else 0.0
    node = conn.getJunction()
    if id(node) not in link_index:
        link_index[id(node)] = _junction_link_indices(node)
    # sumolib exposes the <request foes="..."> bit strings only through areFoes(i, j);
    # the count of '1' bits is what we need, so read the parsed strings directly.
    index = link_index[id(node)].get(id(conn), -1)
    foes = getattr(node, "_foes", {}).get(index, "").count("1") if index >= 0 else 0
    return state, prot, foes, bool(tls)


def read_network(path: str | os.PathLike[str]) -> RoadGraph:
    """Read a SUMO network into a :class:`RoadGraph`; bad input raises :class:`InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such network file")
    net = sumo_net(path)
    if not net.getNodes() and not net.getEdges():
        raise InputError(f"{path}: SUMO network without junctions or edges")

    edges = [
        e
        for e in net.getEdges(withInternal=False)
        if e.getFunction() in _NORMAL_FUNCTIONS and e.allows("passenger")
    ]
    index = {e.getID(): i for i, e in enumerate(edges)}
    # (from edge, to edge) -> connections of passenger lanes.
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
        raise InputError(f"{path}: no junction that a passenger car can pass through")

    # Largest strongly connected set of passenger edges: every goal reachable from every start.
    src = np.fromiter((p[0] for p in pairs), np.int64, len(pairs))
    dst = np.fromiter((p[1] for p in pairs), np.int64, len(pairs))
    n = len(edges)
    adj = sp.csr_matrix((np.ones(len(src)), (src, dst)), shape=(n, n))
    _, labels = connected_components(adj, directed=True, connection="strong")
    sizes = np.bincount(labels)
    core = labels == int(np.argmax(sizes))
    if sizes.max() < 2:
        raise InputError(f"{path}: no junction that a passenger car can pass through (no connected roads)")

    succ: dict[int, list[tuple[int, str]]] = {}
    for (i, j), conns in pairs.items():
        if core[i] and core[j]:
            succ.setdefault(i, []).append((j, conns[0].getDirection()))

    def effective(i: int) -> list[int]:
        """Continuations of edge i; U-turns count only where they are the only way on."""
        options = succ.get(i, [])
        straight_on = [j for j, d in options if d != "t"]
        return straight_on if straight_on else [j for j, _ in options]

    node_of = {e.getToNode().getID(): e.getToNode() for i, e in enumerate(edges) if core[i]}
    is_intersection: dict[str, bool] = {}
    for nid, node in node_of.items():
        incoming = [
            index[e.getID()] for e in node.getIncoming() if e.getID() in index and core[index[e.getID()]]
        ]
        is_intersection[nid] = node.getType() in REGULATED_TYPES or any(
            len(effective(i)) >= 2 for i in incoming
        )
    if not any(is_intersection.values()):
        raise InputError(f"{path}: no junction that a passenger car can pass through (only a loop of road)")

    # Chains from an intersection to the next one.
    starts = [i for i in range(n) if core[i] and is_intersection.get(edges[i].getFromNode().getID(), False)]
    chains: list[list[int]] = []
    for i in starts:
        chain = [i]
        while not is_intersection[edges[chain[-1]].getToNode().getID()]:
            nxt = effective(chain[-1])
            if len(nxt) != 1 or len(chain) > n:
                chain = []
                break
            chain.append(nxt[0])
        if chain:
            chains.append(chain)
    approach_of_start = {c[0]: k for k, c in enumerate(chains)}

    num = len(chains)
    movements = np.full((num, 4), -1, np.int64)
    move_prot = np.full((num, 4), np.nan)
    move_letters: list[tuple[str, ...]] = []
    stop = np.zeros(num, bool)
    tls = np.zeros(num, bool)
    foes = np.zeros(num)
    link_index: dict[int, dict[int, int]] = {}
    for k, chain in enumerate(chains):
        last = chain[-1]
        best: dict[int, tuple[int, str, int]] = {}  # direction -> (partial?, edge id, approach)
        for j, _ in succ.get(last, []):
            target = approach_of_start.get(j)
            if target is None:
                continue
            letter = pairs[(last, j)][0].getDirection()
            d = SUMO_DIRECTION.get(letter)
            if d is None:
                continue
            rank = (int(letter in "LR"), edges[j].getID())
            if d not in best or rank < best[d][:2]:
                best[d] = (*rank, target)
        letters, foe_counts = [], []
        for d, (_, _, target) in best.items():
            infos = [_link_info(net, c, link_index) for c in pairs[(last, chains[target][0])]]
            movements[k, d] = target
            move_prot[k, d] = sum(p for _, p, _, _ in infos) / len(infos)
            letters.extend(s for s, _, _, _ in infos)
            foe_counts.extend(f for _, _, f, _ in infos)
            stop[k] |= any(s in STOP_STATES for s, _, _, _ in infos)
            tls[k] |= any(t for _, _, _, t in infos)
        move_letters.append(tuple(letters))
        foes[k] = sum(foe_counts) / len(foe_counts) if foe_counts else 0.0

    # Keeping one target per direction can strand approaches: restrict to the largest SCC again.
    rows, cols = np.nonzero(movements >= 0)
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, movements[rows, cols])), shape=(num, num))
    _, labels = connected_components(adj, directed=True, connection="strong")
    keep = labels == int(np.argmax(np.bincount(labels))) if num else np.zeros(0, bool)
    if keep.sum() < 2:
        raise InputError(f"{path}: no junction that a passenger car can pass through (no route between two)")
    new_id = np.cumsum(keep) - 1
    kept = np.flatnonzero(keep)
    movements = movements[kept]
    gone = (movements < 0) | ~keep[np.maximum(movements, 0)]
    move_prot = np.where(gone, np.nan, move_prot[kept])
    movements = np.where(gone, -1, new_id[np.maximum(movements, 0)])

    chains = [chains[k] for k in kept]
    to_nodes = [edges[c[-1]].getToNode() for c in chains]
    junction_ids = sorted({nd.getID() for nd in to_nodes})
    jindex = {j: i for i, j in enumerate(junction_ids)}
    nodes = {nd.getID(): nd for nd in to_nodes}
    protection = np.nanmean(move_prot, axis=1)

    return RoadGraph(
        source=path,
        junction_ids=tuple(junction_ids),
        junction_types=tuple(nodes[j].getType() for j in junction_ids),
        junction_xy=np.array([nodes[j].getCoord()[:2] for j in junction_ids], dtype=np.float64).reshape(
            -1, 2
        ),
        approach_edges=tuple(tuple(edges[i].getID() for i in c) for c in chains),
        from_junction=np.array([jindex[edges[c[0]].getFromNode().getID()] for c in chains], np.int64),
        to_junction=np.array([jindex[nd.getID()] for nd in to_nodes], np.int64),
        length=np.array([sum(edges[i].getLength() for i in c) for c in chains], np.float64),
        speed_limit=np.array([min(edges[i].getSpeed() for i in c) for c in chains], np.float64),
        heading=np.array([_heading(edges[c[-1]].getLanes()[0].getShape()) for c in chains], np.int64),
        movements=movements,
        movement_links=tuple(move_letters[k] for k in kept),
        movement_protection=move_prot,
        protection=protection,
        stop_sign=stop[kept],
        traffic_light=tls[kept],
        foes=foes[kept],
    )
