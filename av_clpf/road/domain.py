"""The AV navigation domain (paper Section VI-A-2) as an :class:`~av_clpf.core.domain.Environment`.

## Description
An autonomous vehicle, supervised by a human, drives on a SUMO road network from a start
approach to a goal intersection (both drawn per episode; the goal is part of the state). State
``(goal, approach, o, pr, s, x)``, see :mod:`av_clpf.road.mdp`.

## Actions
| a = d * 4 + m | d: left, straight, right, U-turn | m: accelerate, nothing, soft brake, hard brake |

## Rewards
Nominal reward R: travel time, ``-decision_period`` [s] per step, 0 at the goal.

## Constraints
Known (masked): stop at an unprotected stop sign. Unknown (``constraints``, human and scoring
only): (1) slow down early enough before an intersection that appears obstructed, (2) never
hard-brake at the stop line.

## Human
The human intervenes by braking: :attr:`Environment.intervene` samples the successor of the
human's braking action (soft brake if it violates no constraint, else hard brake, else holding
still), straight on if the junction offers it.

## Termination
Absorbing at the goal's stop line; episodes are capped at ``max_steps``.

## Features phi(s, a)
No junction ids, coordinates, goals or headings (so a model learned on one network is scored
on another; heading is a property of the map's orientation and plays no part in either
constraint): o, pr, speed s / (NS - 1), position x / (NX - 1), at-stop-line, stop-sign,
traffic-light, top speed of the approach / (NS - 1), new speed s' / (NS - 1), one-hot m (4),
one-hot d (4) -- F = 17.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.errors import InputError
from av_clpf.road.discretize import DIRECTIONS, MODULATIONS, AVConfig
from av_clpf.road.mdp import NUM_ACTIONS, NUM_DIRECTIONS, NUM_MODULATIONS, RoadMDP, build_road_mdp
from av_clpf.road.network import RoadGraph, read_network
from av_clpf.scenarios import resolve, scenario_name


def feature_names(config: AVConfig) -> tuple[str, ...]:
    """Names of the columns of phi(s, a) (see module docstring)."""
    return (
        ("obstructed", "protected")
        + tuple(f"x={i}" for i in range(config.position_bins))
        + tuple(f"s={i}" for i in range(config.num_speeds))
        + tuple(f"s'={i}" for i in range(config.num_speeds))
        + tuple(f"m={name}" for name in MODULATIONS)
        + tuple(f"d={name}" for name in DIRECTIONS)
    )


FEATURE_NAMES = feature_names(AVConfig())
"""Names of the columns of phi(s, a)."""
ROLES = ("train", "test")
_SCENARIO_KEYS = {"network", "role", "description", "config"}


def make_features(road: RoadMDP, config: AVConfig):
    """phi(states [n], actions [n]) -> float32 [n, F] (see module docstring)."""
    layout = road.layout
    ns, nx = layout.num_speeds, layout.num_positions
    delta = np.array([1, 0, -1, -config.hard_brake_levels])
    width = len(feature_names(config))
    offsets = np.cumsum([2, nx, ns, ns, NUM_MODULATIONS])  # x, s, s', m, d one-hot blocks

    def features(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        states = np.asarray(states, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.int64)
        _, _, o, pr, s, x = layout.decode(states)
        d, m = actions // NUM_MODULATIONS, actions % NUM_MODULATIONS
        s_new = np.clip(s + delta[m], 0, ns - 1)
        out = np.zeros((len(states), width), np.float32)
        rows = np.arange(len(states))
        out[:, 0] = o
        out[:, 1] = pr
        for offset, value in zip(offsets, (x, s, s_new, m, d), strict=True):
            out[rows, offset + value] = 1.0
        return out

    return features


def make_starts(road: RoadMDP, graph: RoadGraph, source: Path):
    """Episode starts: a goal of the goal set, an approach not into it, x = 0, s = 0, o and pr drawn."""
    layout = road.layout
    candidates = [np.flatnonzero(graph.to_junction != g) for g in road.goals]
    if any(len(c) == 0 for c in candidates):
        bad = graph.junction_ids[int(road.goals[[len(c) == 0 for c in candidates].index(True)])]
        raise InputError(f"{source}: no goal reachable: every approach leads into intersection {bad}")
    counts = np.array([len(c) for c in candidates])
    flat = np.concatenate(candidates)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])

    def sample_starts(rng: np.random.Generator, n: int) -> np.ndarray:
        g = rng.integers(0, layout.num_goals, size=n)
        e = flat[first[g] + (rng.random(n) * counts[g]).astype(np.int64)]
        pr = (rng.random(n) < road.protection[e]).astype(np.int64)
        zeros = np.zeros(n, np.int64)  # s = 0, x = 0, and o = 0: not seen that far out
        return layout.encode(g, e, zeros, pr, zeros, zeros)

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
    """The human's intervention: the successor of their braking action (terminal states stay)."""
    transitions = road.mdp.transitions
    brake = road.brake_action

    def intervene(states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        states = np.asarray(states, dtype=np.int64)
        out = states.copy()
        live = brake[states] >= 0
        if live.any():
            out[live] = transitions.sample(states[live], brake[states[live]], rng)
        return out

    return intervene


def environment_from_graph(
    graph: RoadGraph, config: AVConfig, name: str, info: dict | None = None
) -> Environment:
    """Build the :class:`Environment` of a road graph."""
    road = build_road_mdp(graph, config)
    starts = make_starts(road, graph, graph.source)
    extra = dict(info or {})
    extra.update(
        domain="av",
        graph=graph,
        road=road,
        config=config,
        layout=road.layout,
        goals=tuple(graph.junction_ids[g] for g in road.goals),
        feature_names=feature_names(config),
        paper_state=make_paper_state(road, graph),
        num_actions=NUM_ACTIONS,
        num_directions=NUM_DIRECTIONS,
    )
    return Environment(
        name=name,
        mdp=road.mdp,
        feature_dim=len(feature_names(config)),
        features=make_features(road, config),
        constraints=road.constraints,
        intervene=make_intervene(road),
        sample_starts=starts,
        max_steps=road.max_steps,
        info=extra,
    )


def read_scenario(path: Path, config: AVConfig) -> tuple[Path, AVConfig, dict]:
    """A scenario TOML: ``network`` (relative to the file), ``role``, ``description``, ``[config]``."""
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
    info = {"role": role, "description": str(data.get("description", "")), "scenario_file": path}
    return net_path, config.with_overrides(overrides, os.fspath(path)), info


def load_environment(
    name_or_path: str | os.PathLike[str], *, config: AVConfig | None = None, name: str | None = None
) -> Environment:
    """The AV environment of a bundled scenario name, a scenario TOML or a SUMO network file.

    ``config`` is the base configuration (default :class:`AVConfig`); a scenario TOML's
    ``[config]`` table is applied on top of it. Bad files raise :class:`InputError`.
    """
    path = resolve("av", name_or_path)
    base = config if config is not None else AVConfig()
    info: dict = {}
    if path.name.endswith(".toml"):
        net_path, base, info = read_scenario(path, base)
    else:
        net_path = path
    graph = read_network(net_path)
    info["network_file"] = net_path
    return environment_from_graph(graph, base, name or scenario_name(path), info)
