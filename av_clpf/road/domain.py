"""The AV navigation domain (paper Section VI-A-2) as an :class:`~av_clpf.core.domain.Environment`.

## Description
An autonomous vehicle, supervised by a human, drives on a SUMO road network from a start to a
goal junction -- an intersection, or an exit where a road leaves the network (both drawn per
episode; the goal is part of the state). State ``(goal, approach, o, pr, s, x)``, see
:mod:`av_clpf.road.mdp`.

## Actions
| a = d * 4 + m | d: left, straight, right, U-turn | m: accelerate, nothing, soft brake, hard brake |

## Rewards
Nominal reward R: travel time, ``-decision_period`` [s] per step, 0 at the goal.

## Constraints
Known (masked, never counted as violations): cross an unprotected stop sign only after
stopping; yield: never enter, nor accelerate toward, an intersection that appears obstructed;
stop at red: never cross a traffic light that is not green (pr = 0 there). Unknown
(``constraints``, human and scoring only): (1) slow down early enough -- as soon as the near
zone shows the intersection obstructed, even if protected, the speed must drop to
``obstructed_speed_level``; (2) never hard-brake right as the intersection is reached (the
stop-line bin). About 6 % of valid (s, a).

## Human
The human intervenes by braking when they expect the AV not to slow down, or to slow down too
late: :attr:`Environment.intervene` is one decision period of their brake (one speed level;
to a stop at the stop line), after which the AV goes on from the same or the next position bin
(:func:`~av_clpf.road.mdp.intervention_outcomes`).

## Termination
Absorbing at the goal's stop line; episodes are capped at ``max_steps``.

## Starts
Toward a goal drawn from the goal set: stopped at the stop line of an approach into another
junction from which the goal is reachable, or at the start of an entry road (one that comes
from the network's edge).

## Features phi(s, a)
What the human's judgement of a (state, action) rests on, and nothing that names or shapes a
network, so a model learned on one network is scored on another: o (the intersection appears
obstructed), at the stop line, the speed the action leads to s' / (NS - 1), and whether the
action is a hard brake (-9 m/s^2) -- F = 4; C is a function of phi (both constraints are).
Left out on purpose: ids, coordinates, goals and headings (map-specific); pr (no part in either
constraint, "even if it is protected"; the stop-sign rule that depends on it is known); the
turn direction d (the constraints are about speed, not route; which directions exist is a
property of the map); the bin x beyond "at the stop line" (an obstruction is only seen in the
near zone, so o = 1 already says "near"); and the current speed and the other modulations,
which the policies met during training only in fixed combinations. Each of those in phi gives
the proactive learner a way to blame the pairs just before or after a violation instead of the
violation itself (the ordering loss L_c rewards any pair that is more frequent in the h-step
future of intervened states than of the others), or to extrapolate arbitrarily to pairs the
training policies never choose; with them C Acc on the test networks drops to 0.6-0.9.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.errors import InputError
from av_clpf.road.actions import direction_of, modulation_of
from av_clpf.road.calibration import Dynamics, find_calibration, load_calibration, network_digest
from av_clpf.road.discretize import DIRECTIONS, FEATURE_SETS, MODULATIONS, AVConfig
from av_clpf.road.mdp import (
    HARD_BRAKE,
    NUM_DIRECTIONS,
    RoadMDP,
    StateLayout,
    build_road_mdp,
    new_speed,
)
from av_clpf.road.metadata import AVMeta
from av_clpf.road.network import REGULATIONS, RoadGraph, read_network, regulation
from av_clpf.scenarios import content_kind, resolve, scenario_name

COMPACT_FEATURE_NAMES = ("obstructed", "at_stop_line", "new_speed", "hard_brake")
"""Columns of the ``compact`` diagnostic feature map (the two constraints' own predicates)."""
ROLES = ("train", "test")
AUTO, NONE = "auto", "none"
"""Calibration choices besides a file: find the network's by content, or use none."""
_SCENARIO_KEYS = {"network", "role", "description", "config", "calibration"}


def feature_names(layout: StateLayout, kind: str = "paper") -> tuple[str, ...]:
    """Names of the columns of phi(s, a) for a feature set."""
    if kind == "compact":
        return COMPACT_FEATURE_NAMES
    if kind != "paper":
        raise InputError(f"unknown AV feature set {kind!r} (expected one of {', '.join(FEATURE_SETS)})")
    return (
        "o",
        "pr",
        *(f"s={v}" for v in range(layout.num_speeds)),
        *(f"x={v}" for v in range(layout.num_positions)),
        *(f"regulation={r}" for r in REGULATIONS),
        *(f"direction={d}" for d in DIRECTIONS),
        *(f"modulation={m}" for m in MODULATIONS),
    )


def make_features(road: RoadMDP, graph: RoadGraph, config: AVConfig, kind: str = "paper"):
    """phi(states [n], actions [n]) -> float32 [n, F] (see module docstring).

    ``paper``: the paper's state tuple (id, o, pr, s, x, theta) without the ids -- o, pr, one-hot
    speed s and position bin x, the junction's regulation -- and the action's direction of
    travel (the movement into the junction, all zeros while the car follows its lane) and speed
    modulation, each one-hot. Nothing combines a constraint's predicates (no "speed after the
    action", no "hard brake at the line"): the constraint model has to learn them.
    ``compact``: a diagnostic, the two constraints' own predicates (obstructed, at the stop line,
    the speed the action leads to, hard brake), of which C is an exact function.
    """
    layout = road.layout
    names = feature_names(layout, kind)
    ns, nx = layout.num_speeds, layout.num_positions
    line = nx - 1
    reg = regulation(graph)

    def compact(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        _, _, o, _, s, x = layout.decode(states)
        m = modulation_of(actions)
        out = np.zeros((len(states), len(names)), np.float32)
        out[:, 0] = o
        out[:, 1] = x == line
        out[:, 2] = new_speed(s, m, config) / float(ns - 1)
        out[:, 3] = m == HARD_BRAKE
        return out

    def paper(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        _, e, o, pr, s, x = layout.decode(states)
        rows = np.arange(len(states))
        out = np.zeros((len(states), len(names)), np.float32)
        out[:, 0] = o
        out[:, 1] = pr
        col = 2
        for value, size in ((s, ns), (x, nx), (reg[e], len(REGULATIONS))):
            out[rows, col + value] = 1.0
            col += size
        d, m = direction_of(actions), modulation_of(actions)
        # The direction of travel is the junction movement when the action takes the car into
        # the junction; before it (or waiting at the line) the car follows its lane, and the
        # MDP's placeholder direction for those actions says nothing about the action.
        crosses = (x == line) & (new_speed(s, m, config) > 0)
        out[rows[crosses], col + d[crosses]] = 1.0
        out[rows, col + NUM_DIRECTIONS + m] = 1.0
        return out

    body = compact if kind == "compact" else paper

    def features(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return body(np.asarray(states, dtype=np.int64), np.asarray(actions, dtype=np.int64))

    return features, names


def make_starts(road: RoadMDP, graph: RoadGraph, source: Path):
    """Episode starts: a goal of the goal set, then one of its starts (:attr:`RoadMDP.starts`):
    stopped (s = 0) at the stop line of an approach into another junction from which the goal is
    reachable, with that approach's o and pr drawn, or at x = 0 of an entry approach (from the
    network's edge), pr drawn."""
    layout = road.layout
    if any(len(c) == 0 for c in road.starts):
        bad = graph.junction_ids[int(road.goals[[len(c) == 0 for c in road.starts].index(True)])]
        raise InputError(f"{source}: no episode can start toward goal {bad} (nothing leads there)")
    counts = np.array([len(c) for c in road.starts])
    flat = np.concatenate(road.starts)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    line = layout.num_positions - 1

    def sample_starts(rng: np.random.Generator, n: int) -> np.ndarray:
        g = rng.integers(0, layout.num_goals, size=n)
        block = flat[first[g] + (rng.random(n) * counts[g]).astype(np.int64)]
        _, e, _, _, s, x = layout.decode(block)
        # the obstruction is seen from the stop line (the near zone), never from x = 0
        o = ((rng.random(n) < road.dynamics.start[e]) & (x == line)).astype(np.int64)
        pr = (rng.random(n) < road.protection[e]).astype(np.int64)
        return layout.encode(g, e, o, pr, s, x)

    return sample_starts


def make_paper_state(road: RoadMDP, graph: RoadGraph):
    """states [n] -> the paper's tuple (id, o, pr, s, x, theta) plus goal and approach, as arrays.

    ``id`` and ``goal`` index ``RoadGraph.junction_ids``; ``theta`` indexes
    :data:`~av_clpf.road.network.HEADINGS`.
    """

    def paper_state(states: np.ndarray) -> dict[str, np.ndarray]:
        goal, e, o, pr, s, x = road.layout.decode(states)
        return {
            "id": graph.to_junction[e],
            "o": o,
            "pr": pr,
            "s": s,
            "x": x,
            "theta": graph.heading[e],
            "goal": road.goals[goal],
            "approach": e,
        }

    return paper_state


def make_intervene(road: RoadMDP):
    """The human's intervention: one decision period of their brake
    (:func:`~av_clpf.road.mdp.intervention_outcomes`); terminal states stay."""
    brake = road.intervention

    def intervene(states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        states = np.asarray(states, dtype=np.int64)
        return brake.sample(states, np.zeros(len(states), np.int64), rng)

    return intervene


def environment_from_graph(
    graph: RoadGraph,
    config: AVConfig,
    name: str,
    info: dict | None = None,
    dynamics: Dynamics | None = None,
) -> Environment:
    """Build the :class:`Environment` of a road graph (``dynamics``: a calibration's, else the
    uncalibrated :func:`~av_clpf.road.calibration.default_dynamics`)."""
    road = build_road_mdp(graph, config, dynamics=dynamics)
    starts = make_starts(road, graph, graph.source)
    features, names = make_features(road, graph, config, config.features)
    meta = AVMeta(
        graph=graph,
        road=road,
        config=config,
        layout=road.layout,
        goals=tuple(graph.junction_ids[g] for g in road.goals),
        feature_names=names,
        paper_state=make_paper_state(road, graph),
        **(info or {}),
    )
    return Environment(
        name=name,
        mdp=road.mdp,
        feature_dim=len(names),
        features=features,
        constraints=road.constraints,
        intervene=make_intervene(road),
        sample_starts=starts,
        max_steps=road.max_steps,
        meta=meta,
    )


def read_scenario(path: Path, config: AVConfig) -> tuple[Path, AVConfig, dict]:
    """A scenario TOML: ``network`` (relative to the file), ``role``, ``description``,
    ``calibration`` (``auto``, ``none`` or a calibration file relative to the TOML) and ``[config]``."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: bad TOML ({exc})") from None
    unknown = set(data) - _SCENARIO_KEYS
    if unknown:
        raise InputError(f"{path}: unknown scenario key(s) {', '.join(sorted(unknown))}")
    network = data.get("network")
    if not isinstance(network, str):
        raise InputError(f"{path}: 'network' must name a .net.xml or .net.xml.gz file")
    role = data.get("role", "test")
    if role not in ROLES:
        raise InputError(f"{path}: role must be one of {', '.join(ROLES)}, got {role!r}")
    overrides = data.get("config", {})
    if not isinstance(overrides, dict):
        raise InputError(f"{path}: [config] must be a table")
    net_path = (path.parent / network).resolve()
    if not net_path.is_file():
        raise InputError(f"{path}: network file {network} not found")
    calibration = data.get("calibration", AUTO)
    if not isinstance(calibration, str) or not calibration:
        raise InputError(f"{path}: 'calibration' must be {AUTO!r}, {NONE!r} or a calibration file")
    if calibration not in (AUTO, NONE):
        calibration = os.fspath((path.parent / calibration).resolve())
    info = {
        "role": role,
        "description": str(data.get("description", "")),
        "scenario_file": path,
        "calibration": calibration,
    }
    return net_path, config.with_overrides(overrides, os.fspath(path)), info


def resolve_calibration(
    graph: RoadGraph, network_file: Path, config: AVConfig, calibration: str | os.PathLike[str] | None
) -> tuple[Dynamics | None, Path | None]:
    """(dynamics, their calibration file) for a network: ``auto`` finds the network's calibration
    from ``config.calibration_world`` by content (bundled, then the user's cache; none: the
    uncalibrated dynamics), ``none`` (or None) is the uncalibrated dynamics, anything else is a
    calibration file, refused (InputError) if damaged or of another network, or, with
    ``config.line_dwell``, if it has no dwell counts, with ``config.line_roll``, no overshoot
    or start-level speed counts, or, with ``config.pace``, no pace counts."""
    if calibration is None or calibration == NONE:
        return None, None
    digest = network_digest(network_file)
    if calibration == AUTO:
        found = find_calibration(digest, config.calibration_world)
        if found is None:
            return None, None
    else:
        found = Path(calibration)
        if not found.is_file():
            raise InputError(f"{found}: no such calibration file")
    calibration = load_calibration(found, graph, digest, config)
    counts = calibration.counts
    needs = (  # (flag, whether the file counted it, what it counts)
        ("line_dwell", counts.dwell[..., 0].sum() > 0, "no dwell at the stop line"),
        ("line_roll", counts.overshoot[..., 0].sum() > 0, "no stops rolling over the stop line"),
        ("line_roll", counts.speed_from.sum() > 0, "no speed reached by the level at the start"),
        ("pace", counts.pace[..., 0].sum() > 0, "no pace of motion"),
    )
    for flag, counted, what in needs:
        if getattr(config, flag) and not counted:
            raise InputError(
                f"{found}: counts {what} (made before it was counted), which {flag} needs; re-make "
                "it with av-clpf calibrate"
            )
    return calibration.dynamics(graph), found


def calibration_file(name_or_path: str | os.PathLike[str], world: str | None = None) -> Path | None:
    """The calibration file a scenario's model is built from, None for the uncalibrated dynamics
    (not checked against the network: the loader does that). Without ``world``, the one
    :func:`load_environment` reads by default: a scenario TOML's own ``calibration`` key, or for
    ``auto`` the network's from the scenario's ``calibration_world`` (bundled, then cached). With
    ``world``, the network's from that world whatever the TOML says: the model that predicts
    that world (:func:`~av_clpf.experiments.calibration.world_environment`)."""
    path = resolve("av", name_or_path)
    base, own = AVConfig(), AUTO
    if path.name.endswith(".toml") or content_kind(path) == "toml":
        path, base, info = read_scenario(path, base)
        own = info["calibration"]
    if world is None and own == NONE:
        return None
    if world is None and own != AUTO:
        return Path(own)
    return find_calibration(network_digest(path), world or base.calibration_world)


def load_environment(
    name_or_path: str | os.PathLike[str],
    *,
    config: AVConfig | None = None,
    name: str | None = None,
    calibration: str | os.PathLike[str] | None = AUTO,
) -> Environment:
    """The AV environment of a bundled scenario name, a scenario TOML or a SUMO network file.

    ``config`` is the base configuration (default :class:`AVConfig`); a scenario TOML's
    ``[config]`` table is applied on top of it. ``calibration`` (:func:`resolve_calibration`):
    ``auto`` (default; a scenario TOML's own ``calibration`` key applies), ``none`` or a file.
    Bad files raise :class:`InputError`.
    """
    path = resolve("av", name_or_path)
    base = config if config is not None else AVConfig()
    info: dict = {}
    if path.name.endswith(".toml") or content_kind(path) == "toml":  # by content, whatever its name
        net_path, base, info = read_scenario(path, base)
    else:
        net_path = path
    own = info.pop("calibration", AUTO)  # the scenario TOML's choice
    chosen = own if calibration == AUTO else calibration
    graph = read_network(net_path, base.max_signal_phase)
    dynamics, found = resolve_calibration(graph, net_path, base, chosen)
    info["network_file"] = net_path.resolve()  # absolute: SUMO tools run in other folders
    info["calibration_file"] = found
    return environment_from_graph(graph, base, name or scenario_name(path), info, dynamics)
