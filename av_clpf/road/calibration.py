"""The AV MDP's dynamics, measured in a continuous world (paper Section VI-A-2).

The paper gives the AV state (id, o, pr, s, x, theta) but not how o and pr evolve. The tabular
model here treats each as a per-period Markov process on each approach, and this module holds
the numbers of those processes (:class:`Dynamics`) and how they are estimated from a driving
world (:class:`Calibration`), so that the MDP, the simulated human (who foresees with the MDP's
dynamics, eqs. 3-6) and the scoring predict what the worlds do:

* **Obstruction o** (the junction ahead appears obstructed) is seen only from the near zone, the
  last ``near_bins`` bins of an approach, stop line included. On entering the zone o = 1 with
  probability ``entry``; inside it an apparent obstruction appears with probability ``appear``
  and clears with probability ``clear`` per decision period, each in three contexts: the car
  *moving* before the stop-line bin (or standing there behind an obstruction), *standing* at the
  stop line the whole period (waiting), or in the stop-line bin otherwise (*line*: arriving,
  dwelling short of the line, braking there). An episode that starts stopped at a stop line sees
  o = 1 with probability ``start``.
* **Signal pr** at a traffic light switches (green -> not green, not green -> green) with
  probabilities ``signal`` per period.
* **Time to cross**: crossing a junction takes the MDP one step into x = 0 of the next approach;
  in a world the car then still drives through the junction. ``hold`` is the fraction of the
  distance its speed would cover that a car at x = 0 loses to it.
* **Pace**: before the stop line the MDP moves a car (v(s) + v(s')) / 2 x dt metres in a period
  from level s to level s'; in a world the speed within a level varies (a car "at 4.5 m/s" may
  drive 3-6.7 m/s), a change of level happens early or late in the period, and a chain of edges
  runs through the junctions it contracts, whose internal lanes add distance the bins do not
  have. ``pace`` is the ratio of the bins a world's car advanced to the bins that rule gives, per
  approach and (s, s').
* **Dwell at the line**: the MDP's stop-line bin is where the junction is reached, and a car
  that leaves it moving crosses in that step; in a world the bin is metres long, and a car in it
  may still be short of the line a period later (where an obstruction can still appear ahead of
  it). ``dwell`` is the probability of that, per approach and speed level reached (a slow car
  dwells longer); the MDP uses it with
  :attr:`~av_clpf.road.discretize.AVConfig.line_dwell`.
* **Rolling over the line**: the mirror of the dwell. A car that brakes to a stop in the
  stop-line bin while moving stops, in the MDP, at the line; in a world the line may be closer
  than its braking distance and it rolls into the junction. ``overshoot`` is the probability of
  that, per approach and speed level at the start of the period; the MDP uses it with
  :attr:`~av_clpf.road.discretize.AVConfig.line_roll` (on top of ``line_dwell``: without it a
  car that dwelled short of the line and must stop there, at a stop sign or for an obstruction,
  stops and then dwells again, as if it were a bin away).
* **Speed reached**: the MDP's modulation commands a speed level; in a world a leader, a queue
  or a car with right of way may hold the car below it (at the stop line: keep it from crossing).
  ``speed`` is the distribution of the level reached given the level commanded, in seven contexts
  (before the near zone; in it, by the obstruction at the start and the end of the period, since
  an obstruction that appears is what makes a world's car brake for the yield rule; at the line,
  clear or obstructed). ``speed_from`` is the same by the level at the period's start too: a car
  accelerating from a standstill often ends a period below its command (highway-env's speed lag),
  one that keeps or lowers its speed almost never does; pooled over the start it charges the
  lag of the first to the second (the MDP uses it with ``line_roll``).
* **Held on arriving at the line**: a world's car brakes for an obstruction as soon as it is
  near the line (highway-env's hold within ``rule_distance``, SUMO's right of way), which the
  MDP's yield rule does only at the next decision, in the stop-line bin. ``arrival`` is the
  probability that a car which reached its commanded level and arrived in the stop-line bin as
  the junction appeared obstructed was held back a level in that period instead, by the
  obstruction at the period's start and the level commanded.

Without a calibration (:func:`default_dynamics`) the numbers come from :class:`AVConfig`'s
hand-set formula (obstruction from the junction's foe links, clearing at ``obstruction_clear``,
the signal plan's run lengths, no hold). A calibration counts, per approach, the transitions of
o, pr and x that a world shows when an exploring ego drives the network's own traffic
(:mod:`av_clpf.worlds.calibrate` does the driving), and estimates each rate by pooling the
approach's counts toward those of its class (regulation x foe links), and the class toward all
approaches, with :attr:`CalibrationConfig.prior_strength` pseudo-counts: approaches with much
data keep their own rate, thin ones borrow their class's. A file records the counts behind every
rate; rates are recomputed from the counts on loading, so a damaged or edited file is refused.

Structural zeros are kept: an approach without foe links is never obstructed, one without a
signal never switches; every other rate lies in ``[rate_floor, 1 - rate_floor]`` so that the
MDP's support (and so its states, masks and the policies over them) does not depend on which
calibration is loaded.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Literal

import numpy as np

from av_clpf.errors import InputError
from av_clpf.road.discretize import CALIBRATION_WORLDS, AVConfig, speed_context, zone_start
from av_clpf.road.network import REGULATIONS, RoadGraph, regulation

WORLDS = CALIBRATION_WORLDS
"""The continuous worlds a calibration can come from."""
World = Literal["highway-env", "sumo"]
DIGEST_CHARS = 20
"""Hex digits of the network's SHA-256 in a calibration's file name."""
FORMAT = "av-clpf calibration"
VERSION = 3
"""Version 2 counts the stop-line bin's own obstruction rates (``line``), version 3 the hold on
arriving at the line (``arrival``); a version-1 file loads, its line taking the moving rates
(which it counted there too), a version-1 or 2 file without the hold."""
READABLE_VERSIONS = (1, 2, VERSION)
CONTEXTS = ("moving", "standing", "line")
"""Obstruction contexts: the car in the near zone before the stop-line bin, standing at the stop
line the whole period, or in the stop-line bin otherwise."""
MOVING, STANDING, LINE = 0, 1, 2
LINE_RATES = ("appear_line", "clear_line")
"""The stop-line bin's rates, counted since version 2. At the line the junction is nearest: in
the exploring drives of six bundled networks in highway-env (seed 0, 32,400 periods in the zone)
an obstruction seen there cleared at 0.145 per period against 0.217 before the bin (lower on
each network), and appeared at 0.180 against 0.165, 1.6x on test3 and 0.8x on train; SUMO (19,400
periods): 0.132 against 0.141 and 0.066 against 0.051. Pooled with the rest of the zone, a hard
brake at the line (C2) was mispredicted network by network (``docs/av.md``)."""
RATES = ("entry", "start", "appear_moving", "appear_standing", "clear_moving", "clear_standing", *LINE_RATES)
"""The obstruction rates of an approach, each estimated from (trials, events) counts."""
SIGNAL_RATES = ("turns_red", "turns_green")
"""Per-period switches of a traffic light's pr: green -> not green, not green -> green."""
PACE_BOUNDS = (0.25, 2.0)
"""A pace lies within these bounds (a guard: pooled over the exploring drives of six bundled
networks the ratios lie in 0.59-1.41 by (s, s'), ``docs/av.md``) [-]; the counting leaves out
periods that a pace up to the upper bound could carry into the stop-line bin, where the line
would cut the move short."""
PER_LEVEL = ("dwell", "overshoot")
"""The rates estimated per speed level from (trials, events) counts [E, NS, 2] (level 0 has none):
the dwell by the level reached, the overshoot by the level at the start."""
SPEED_CONTEXTS = (
    "before zone",
    "zone, stays clear",
    "zone, becomes obstructed",
    "zone obstructed, clears",
    "zone, stays obstructed",
    "line",
    "line obstructed",
)
"""Where a commanded speed is reached or not (:func:`~av_clpf.road.mdp.speed_context`): before
the near zone; in it, by the obstruction at the period's start and end; at the stop line."""
FOE_BUCKETS = (0.0, 2.0, 4.0, 8.0)
"""Upper bounds of the foe-link classes (mean foe links over an approach's movements): (0, 2],
(2, 4], (4, 8], above 8; no foes is a class of its own (never obstructed)."""


@dataclass(frozen=True)
class CalibrationConfig:
    """How counts become rates."""

    prior_strength: float = 20.0
    """Pseudo-counts with which an approach's rate is pooled toward its class's, and a class's
    toward all approaches' (a Beta prior of this weight centred on the pooled rate) [trials]."""
    rate_floor: float = 1e-3
    """Every rate that is not a structural zero lies in [floor, 1 - floor] [probability]."""

    def __post_init__(self) -> None:
        if self.prior_strength <= 0 or not 0.0 < self.rate_floor < 0.5:
            raise ValueError("prior_strength must be > 0 and rate_floor in (0, 0.5)")


@dataclass(frozen=True)
class Dynamics:
    """Per-approach numbers of the o, pr and crossing processes that the MDP uses (module docstring)."""

    entry: np.ndarray
    """P(o = 1) on entering the near zone, float64 [E]."""
    start: np.ndarray
    """P(o = 1) at an episode start stopped at the stop line, float64 [E]."""
    appear: np.ndarray
    """P(o: 0 -> 1) per period inside the zone, by :data:`CONTEXTS`, float64 [E, 3]."""
    clear: np.ndarray
    """P(o: 1 -> 0) per period inside the zone, by :data:`CONTEXTS`, float64 [E, 3]."""
    signal: np.ndarray
    """P(pr switches) per period at a traffic light, (turns not green, turns green), float64 [E, 2];
    0 without a signal."""
    hold: np.ndarray
    """Fraction of the distance its speed covers that a car at x = 0 loses to the junction it is
    still crossing, float64 [E]."""
    dwell: np.ndarray
    """P(still on the approach, in the stop-line bin, after a period that left the bin moving, by
    the speed level reached), float64 [E, NS], 0 at level 0 (that waits, ``speed``); 0
    uncalibrated (the MDP's original motion: leaving the line moving crosses)."""
    overshoot: np.ndarray
    """P(past the line, in the junction, after a period that braked to a stop in the stop-line bin
    while moving, by the speed level at the period's start), float64 [E, NS], 0 at level 0; 0
    uncalibrated and in a file made before it was counted (a stop at the line stops there)."""
    speed: np.ndarray
    """P(speed level r reached | level c commanded), [E, context, c, r] (:data:`SPEED_CONTEXTS`),
    float64, zero above r = c: the world's traffic (a leader, a queue, a car that has right of
    way) may hold the car below its command; at the stop line a crossing that reaches 0 waits."""
    source: str = "uncalibrated"
    """``uncalibrated`` (AVConfig's formula) or ``<world> calibration <sha256 prefix>``."""
    speed_from: np.ndarray | None = None
    """``speed`` by the level at the period's start too: P(r reached | level s at the start, c
    commanded), [E, context, s, c, r], float64; None uncalibrated and in a file made before it
    was counted."""
    pace: np.ndarray | None = None
    """Bins a car advances before the stop line per bin of the MDP's motion rule, by the level at
    the start and the level reached, [E, NS, NS], float64; None (a pace of 1) uncalibrated and in
    a version-1 file."""
    arrival: np.ndarray | None = None
    """P(held back a level | reached the commanded level c and arrived in the stop-line bin from
    the near zone with o = 1 at the end), by o at the start and c, [E, 2, NS], float64, 0 at
    c = 0, the same on every approach (:func:`held_on_arrival`: the world's controller, pooled);
    None (never) uncalibrated and in a file made before it was counted (versions 1, 2)."""


def obstruction_probability(foes: np.ndarray, config: AVConfig) -> np.ndarray:
    """The uncalibrated P(o = 1) of an approach from its mean number of foe links n (SUMO
    ``<request foes>``): ``clip(scale * max * (1 - exp(-n / foe_scale)), 0, 1)``; a junction without
    foes never appears obstructed."""
    p = (
        config.obstruction_scale
        * config.obstruction_max
        * (1.0 - np.exp(-np.asarray(foes) / config.obstruction_foe_scale))
    )
    return np.clip(p, 0.0, 1.0)


def default_dynamics(graph: RoadGraph, config: AVConfig) -> Dynamics:
    """The dynamics without a calibration: o enters at :func:`obstruction_probability` and then
    appears and clears so that this is also its stationary probability (clearing at
    ``obstruction_clear``); the signal switches with the plan's mean run lengths; no hold; every
    commanded speed is reached."""
    ns = config.num_speeds
    reached = np.broadcast_to(np.eye(ns), (graph.num_approaches, len(SPEED_CONTEXTS), ns, ns)).copy()
    q = obstruction_probability(graph.foes, config)
    clear = np.full(graph.num_approaches, config.obstruction_clear)
    appear = np.where(q < 1.0, q * clear / np.maximum(1.0 - q, 1e-12), 1.0)
    return Dynamics(
        entry=q,
        start=q.copy(),
        appear=np.stack([appear] * len(CONTEXTS), axis=1),
        clear=np.stack([clear] * len(CONTEXTS), axis=1),
        signal=1.0 - np.exp(-graph.signal_rates * config.decision_period),
        hold=np.zeros(graph.num_approaches),
        dwell=np.zeros((graph.num_approaches, ns)),
        overshoot=np.zeros((graph.num_approaches, ns)),
        speed=reached,
    )


# -- counts and estimation ----------------------------------------------------------------------
@dataclass
class Counts:
    """Per-approach (trials, events) counts of what a world showed, int64 or float64 [E, 2] each."""

    entry: np.ndarray
    start: np.ndarray
    appear_moving: np.ndarray
    appear_standing: np.ndarray
    clear_moving: np.ndarray
    clear_standing: np.ndarray
    appear_line: np.ndarray
    """All zero in a file made before the line was counted apart (version 1)."""
    clear_line: np.ndarray
    turns_red: np.ndarray
    turns_green: np.ndarray
    hold: np.ndarray
    """(bins the MDP's motion predicts from x = 0, bins fewer that the car advanced): the moment
    estimate of ``hold`` is their ratio (:func:`count_transitions`)."""
    dwell: np.ndarray
    """Per speed level reached: (periods that left the stop-line bin moving, those still on the
    approach at the line after it), [E, NS, 2]; all zero in a file made before dwell was counted."""
    overshoot: np.ndarray
    """Per speed level at the start: (periods in the stop-line bin moving that commanded a stop,
    those that ended past the line, in the junction), [E, NS, 2]; all zero in a file made before
    it was counted."""
    speed: np.ndarray
    """Periods per (context, commanded level, level reached), [E, context, NS, NS]."""
    speed_from: np.ndarray
    """Periods per (context, level at the start, commanded level, level reached),
    [E, context, NS, NS, NS]; all zero in a file made before it was counted."""
    pace: np.ndarray
    """Per (level at the start, level reached): (bins the MDP's motion rule gives, bins the car
    advanced) over the periods before the stop line that no pace up to
    :data:`PACE_BOUNDS`' upper bound carries into it, [E, NS, NS, 2]; all zero in a version-1 file."""
    arrival: np.ndarray
    """Per (o at the start, level at the start, level commanded): (the periods' probability under
    the MDP's motion rule of arriving in the stop-line bin if the command is reached, periods that
    reached it and arrived there), over the periods in the near zone before the bin that end with
    o = 1 on the approach, [E, 2, NS, NS, 2]; all zero in a file made before it was counted."""

    @staticmethod
    def zeros(num_approaches: int, num_speeds: int) -> Counts:
        shaped = ("speed", "speed_from", "dwell", "overshoot", "pace", "arrival")
        pairs = {f.name: np.zeros((num_approaches, 2)) for f in fields(Counts) if f.name not in shaped}
        return Counts(
            **pairs,
            dwell=np.zeros((num_approaches, num_speeds, 2)),
            overshoot=np.zeros((num_approaches, num_speeds, 2)),
            speed=np.zeros((num_approaches, len(SPEED_CONTEXTS), num_speeds, num_speeds)),
            speed_from=np.zeros((num_approaches, len(SPEED_CONTEXTS), num_speeds, num_speeds, num_speeds)),
            pace=np.zeros((num_approaches, num_speeds, num_speeds, 2)),
            arrival=np.zeros((num_approaches, 2, num_speeds, num_speeds, 2)),
        )

    def add(self, other: Counts) -> None:
        for f in fields(self):
            getattr(self, f.name)[...] += getattr(other, f.name)


def count_transitions(
    graph: RoadGraph,
    config: AVConfig,
    layout,
    states: np.ndarray,
    commanded: np.ndarray,
    next_states: np.ndarray,
    first: np.ndarray,
) -> Counts:
    """What a world showed, as :class:`Counts`, from decision periods read off it.

    Args:
        graph, config, layout: The AV network, its constants and its state layout.
        states: The discrete state read at the start of each period, int64 [n].
        commanded: The speed level the period's action commanded (the modulation's), int64 [n].
        next_states: The state read at its end, int64 [n].
        first: The period is an episode's first (its state is an episode start), bool [n].

    The contexts follow :func:`~av_clpf.road.mdp.outcomes`: standing = at the stop line at speed 0
    at the start and the end of the period; the level reached is read at the end of the period,
    on the same approach or, after a crossing, at x = 0 of the next; the hold compares the bins
    advanced from x = 0 with those the MDP's motion predicts at the same speeds.
    """

    states, nxt = np.asarray(states, np.int64), np.asarray(next_states, np.int64)
    _, e, o, pr, s, x = layout.decode(states)
    _, e2, o2, pr2, s2, x2 = layout.decode(nxt)
    commanded = np.asarray(commanded, np.int64)
    zone, line = zone_start(config), layout.num_positions - 1
    same = e2 == e
    out = Counts.zeros(graph.num_approaches, layout.num_speeds)

    def tally(name: str, where: np.ndarray, event: np.ndarray) -> None:
        c = getattr(out, name)
        np.add.at(c[:, 0], e[where], 1.0)
        np.add.at(c[:, 1], e[where], event[where].astype(np.float64))

    tally("start", np.asarray(first, bool) & (x == line), o == 1)
    tally("entry", same & (x < zone) & (x2 >= zone), o2 == 1)
    inside = same & (x >= zone) & (x2 >= zone)
    standing = (x == line) & (s == 0) & (s2 == 0)  # stood at the line the whole period
    for name, ctx in (("moving", x < line), ("standing", standing), ("line", (x == line) & ~standing)):
        tally(f"appear_{name}", inside & ctx & (o == 0), o2 == 1)
        tally(f"clear_{name}", inside & ctx & (o == 1), o2 == 0)
    light = same & graph.traffic_light[e]
    tally("turns_red", light & (pr == 1), pr2 == 0)
    tally("turns_green", light & (pr == 0), pr2 == 1)
    at0 = same & (x == 0)
    v = np.asarray(config.speed_levels)
    per_speed = config.decision_period * 0.5 / np.maximum(graph.length / layout.num_positions, 1e-3)[e]
    bins = per_speed * (v[s] + v[commanded])
    np.add.at(out.hold[:, 0], e[at0], bins[at0])
    np.add.at(out.hold[:, 1], e[at0], (bins - (x2 - x))[at0])
    # the level reached (a period that ended above its command reached the command)
    reached = np.minimum(s2, commanded)
    # the pace: bins advanced before the line against the motion rule at the level reached
    rule = per_speed * (v[s] + v[reached])
    # (nor one that ended in the stop-line bin all the same: faster than the bound, or cut short)
    free = same & (x > 0) & (x + np.floor(PACE_BOUNDS[1] * rule) + 1 <= line - 1) & (rule > 0) & (x2 < line)
    np.add.at(out.pace[:, :, :, 0], (e[free], s[free], reached[free]), rule[free])
    np.add.at(out.pace[:, :, :, 1], (e[free], s[free], reached[free]), (x2 - x)[free].astype(np.float64))
    # arriving in the stop-line bin from the zone as the junction appears obstructed: the chance
    # that the motion rule at the commanded level carries the car there (stochastic rounding, as
    # the MDP moves it), and whether it reached the command and arrived
    k0, frac = np.floor(bins), bins - np.floor(bins)  # bins: the rule at the commanded level
    could = (1.0 - frac) * (x + k0 >= line) + frac * (x + k0 + 1 >= line)
    seen = same & (x >= max(zone, 1)) & (x < line) & (o2 == 1) & (commanded > 0)
    key = (e[seen], o[seen], s[seen], commanded[seen])
    np.add.at(out.arrival[..., 0], key, could[seen])
    np.add.at(out.arrival[..., 1], key, ((x2 == line) & (reached == commanded))[seen].astype(np.float64))
    # leaving the stop-line bin moving: crossed, or still short of the line (speed reached > 0)
    crossed = (e2 != e) & (x == line)
    left = (x == line) & (commanded > 0) & (s2 > 0) & (crossed | (same & (x2 == line)))
    np.add.at(out.dwell[:, :, 0], (e[left], s2[left]), 1.0)
    np.add.at(out.dwell[:, :, 1], (e[left], s2[left]), (~crossed[left]).astype(np.float64))
    # braking to a stop in the stop-line bin while moving: stopped short of the line, or rolled over it
    stop = (x == line) & (s > 0) & (commanded == 0) & (crossed | (same & (x2 == line)))
    np.add.at(out.overshoot[:, :, 0], (e[stop], s[stop]), 1.0)
    np.add.at(out.overshoot[:, :, 1], (e[stop], s[stop]), crossed[stop].astype(np.float64))
    # the level reached, on the same approach or, having crossed, at x = 0 of the next one
    moved = same | crossed
    ctx = speed_context(x, o, o2, config)
    np.add.at(out.speed, (e[moved], ctx[moved], commanded[moved], reached[moved]), 1.0)
    np.add.at(out.speed_from, (e[moved], ctx[moved], s[moved], commanded[moved], reached[moved]), 1.0)
    return out


def approach_class(graph: RoadGraph) -> tuple[np.ndarray, tuple[str, ...]]:
    """(class index of each approach [E], class names): the junction's regulation x foe-link bucket."""
    bounds = np.asarray(FOE_BUCKETS)
    bucket = np.where(graph.foes <= 0, 0, np.maximum(np.searchsorted(bounds, graph.foes, side="left"), 1))
    labels = ["no foes"] + [f"foes ({lo:g}, {hi:g}]" for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
    labels.append(f"foes > {bounds[-1]:g}")
    names = tuple(f"{r}, {b}" for r in REGULATIONS for b in labels)
    return regulation(graph) * len(labels) + bucket, names


def pooled_ratio(counts: np.ndarray, classes: np.ndarray, allowed: np.ndarray, strength: float) -> np.ndarray:
    """events / trials of each approach [E] from counts [E, 2] (trials, events), pooled: the
    approach's ratio shrunk toward its class's with ``strength`` pseudo-trials, the class's toward
    all allowed approaches' the same way; 0 where not ``allowed``."""
    n = np.where(allowed, counts[:, 0], 0.0).astype(np.float64)
    ev = np.where(allowed, counts[:, 1], 0.0).astype(np.float64)
    overall = (ev.sum() + 0.5) / (n.sum() + 1.0)  # half an event in one trial when nothing was seen
    out = np.zeros(len(n))
    for c in np.unique(classes[allowed]):
        m = allowed & (classes == c)
        rate_c = (ev[m].sum() + strength * overall) / (n[m].sum() + strength)
        out[m] = (ev[m] + strength * rate_c) / (n[m] + strength)
    return out


def pooled_speed(counts: np.ndarray, classes: np.ndarray, strength: float, floor: float) -> np.ndarray:
    """P(level reached | level commanded) per approach and context, [E, context, NS, NS], from
    counts of the same shape: each approach's distribution pooled toward its class's, the class's
    toward all approaches', and those toward "every command is reached" (one pseudo-period),
    each with ``strength`` pseudo-periods; every level at or below the command keeps at least
    ``floor``."""
    ns = counts.shape[-1]
    reach = np.tril(np.ones((ns, ns)))  # reached <= commanded
    eye = np.eye(ns)
    total = counts.sum(axis=0)
    overall = (total + eye) / (total.sum(axis=-1, keepdims=True) + 1.0)
    out = np.zeros_like(counts, dtype=np.float64)
    for c in np.unique(classes):
        m = classes == c
        n_c = counts[m].sum(axis=0)
        p_c = (n_c + strength * overall) / (n_c.sum(axis=-1, keepdims=True) + strength)
        n_e = counts[m]
        out[m] = (n_e + strength * p_c) / (n_e.sum(axis=-1, keepdims=True) + strength)
    out = np.maximum(out * reach, floor * reach)
    return out / out.sum(axis=-1, keepdims=True)


def speed_from(counts: np.ndarray, classes: np.ndarray, strength: float, floor: float) -> np.ndarray | None:
    """:func:`pooled_speed` of each level at the start apart, [E, context, s, c, r] from counts of
    that shape; None without counts (a file made before they were counted)."""
    if counts.sum() == 0:
        return None
    e, ctx, ns = counts.shape[0], counts.shape[1], counts.shape[2]
    flat = pooled_speed(counts.reshape(e, ctx * ns, ns, ns), classes, strength, floor)
    return flat.reshape(counts.shape)


def held_on_arrival(counts: Counts, floor: float) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """(P(held back a level on arriving) [2, NS] by o at the start and the level commanded, the
    speed counts, the speed counts by start level), all approaches pooled; (None, the counts as
    they are) without arrival counts (a file before version 3).

    The MDP draws the level reached, then the position, and holds an arrival at the command back
    a level with probability h; the counts see only the outcome. With, per (approach, start level)
    cell of the zone context that ends obstructed, N periods, O that reached the command c, K
    that reached it and arrived, and F = sum over the periods of the probability that the motion
    rule at c carries them into the stop-line bin: E[K] = (1 - h) P(c) F with P(c) the share that
    reached c before the hold, (O + D) / N, D = K h / (1 - h) the held ones. Summed over the cells,
    1 - h = sum K (1 - F / N) / sum F (O - K) / N; the held ones D are moved back to level c in
    the speed counts, so that P is the level reached before the hold, as the MDP draws it."""
    c = counts.arrival
    if c[..., 0].sum() == 0 or counts.speed_from.sum() == 0:
        return None, counts.speed, counts.speed_from
    speed, by_start = counts.speed.astype(np.float64), counts.speed_from.astype(np.float64)
    held = np.zeros(c.shape[1:2] + c.shape[3:4])
    for o in (0, 1):
        ctx = SPEED_CONTEXTS.index(("zone, becomes obstructed", "zone, stays obstructed")[o])
        for cmd in range(1, c.shape[3]):
            f, kept = c[:, o, :, cmd, 0], c[:, o, :, cmd, 1]  # [E, start]
            cell = by_start[:, ctx, :, cmd, :]
            n = np.maximum(cell.sum(axis=-1), 1e-12)
            den = (f * (cell[..., cmd] - kept) / n).sum()
            if den <= 0:
                continue
            u = float(np.clip((kept * (1.0 - f / n)).sum() / den, floor, 1.0))
            held[o, cmd] = 1.0 - u
            moved = np.minimum(kept * (1.0 - u) / u, cell[..., cmd - 1])
            by_start[:, ctx, :, cmd, cmd] += moved
            by_start[:, ctx, :, cmd, cmd - 1] -= moved
            # the same periods without the start level (a world's counts: speed_from summed)
            moved = np.minimum(moved.sum(axis=1), speed[:, ctx, cmd, cmd - 1])
            speed[:, ctx, cmd, cmd] += moved
            speed[:, ctx, cmd, cmd - 1] -= moved
    return np.clip(held, 0.0, 1.0 - floor), speed, by_start


def estimate(counts: Counts, graph: RoadGraph, config: CalibrationConfig) -> Dynamics:
    """The dynamics from a world's counts: every rate :func:`pooled_ratio`, clipped to
    [floor, 1 - floor] except the structural zeros (no foe links: never obstructed; no signal:
    never switches); ``hold`` in [0, 1 - floor]; ``dwell`` (``overshoot``) 0 at a level no period
    left (stopped at) a stop line at (at level 0, and in a file made before it was counted)."""
    classes, _ = approach_class(graph)
    k, lo = config.prior_strength, config.rate_floor
    foes = graph.foes > 0
    signal = graph.traffic_light & (graph.signal_rates > 0).all(axis=1)
    everywhere = np.ones(graph.num_approaches, bool)

    def rate(name: str, allowed: np.ndarray) -> np.ndarray:
        pooled = pooled_ratio(getattr(counts, name), classes, allowed, k)
        return np.where(allowed, np.clip(pooled, lo, 1 - lo), 0.0)

    def obstruction(kind: str) -> np.ndarray:
        """appear or clear by :data:`CONTEXTS`, [E, 3]; the line's without a trial there (a
        version-1 file, or no car ever in a stop-line bin) the moving one."""
        moving = rate(f"{kind}_moving", foes)
        line_counts = getattr(counts, f"{kind}_line")
        line = rate(f"{kind}_line", foes) if line_counts[foes, 0].sum() > 0 else moving
        return np.stack([moving, rate(f"{kind}_standing", foes), line], axis=1)

    def pace() -> np.ndarray | None:
        """:data:`Dynamics.pace` [E, NS, NS]: 1 for a pair of levels no period showed."""
        c = counts.pace
        if c[..., 0].sum() == 0:
            return None
        out = np.ones(c.shape[:3])
        for s in range(c.shape[1]):
            for r in range(c.shape[2]):
                if c[:, s, r, 0].sum() > 0:
                    out[:, s, r] = np.clip(pooled_ratio(c[:, s, r], classes, everywhere, k), *PACE_BOUNDS)
        return out

    def per_level(name: str) -> np.ndarray:
        """A :data:`PER_LEVEL` rate [E, NS]: 0 at level 0 and at a level without trials."""
        c = getattr(counts, name)
        out = np.zeros(c.shape[:2])
        for r in range(1, c.shape[1]):
            if c[:, r, 0].sum() > 0:
                out[:, r] = np.clip(pooled_ratio(c[:, r], classes, everywhere, k), lo, 1 - lo)
        return out

    held, speed_counts, from_counts = held_on_arrival(counts, lo)
    return Dynamics(
        entry=rate("entry", foes),
        start=rate("start", foes),
        speed=pooled_speed(speed_counts, classes, k, lo),
        speed_from=speed_from(from_counts, classes, k, lo),
        arrival=None if held is None else np.broadcast_to(held, (graph.num_approaches, *held.shape)).copy(),
        appear=obstruction("appear"),
        clear=obstruction("clear"),
        signal=np.stack([rate("turns_red", signal), rate("turns_green", signal)], axis=1),
        hold=np.clip(pooled_ratio(counts.hold, classes, everywhere, k), 0.0, 1.0 - lo),
        dwell=per_level("dwell"),
        overshoot=per_level("overshoot"),
        pace=pace(),
    )


# -- files --------------------------------------------------------------------------------------
def discretization(config: AVConfig) -> dict:
    """The AV constants a calibration's counts depend on, JSON-ready."""
    return {
        "decision_period": config.decision_period,
        "speed_levels": list(config.speed_levels),
        "position_bins": config.position_bins,
        "near_bins": config.near_bins,
        "max_signal_phase": config.max_signal_phase,
    }


def network_digest(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a network's XML without its comments (decompressed, so a .net.xml and its .gz
    share it). netconvert and netgenerate open every file with a comment holding the time it was
    generated and the options, so the same network generated twice would otherwise be two."""
    path = Path(path)
    with open(path, "rb") as fh:
        gz = fh.read(2) == b"\x1f\x8b"
    with (gzip.open if gz else open)(path, "rb") as fh:
        xml = fh.read()
    return hashlib.sha256(_XML_COMMENT.sub(b"", xml)).hexdigest()


_XML_COMMENT = re.compile(rb"<!--.*?-->", re.DOTALL)


@dataclass(frozen=True)
class Calibration:
    """A world's counts on one network and the dynamics estimated from them."""

    world: str
    """Which world was driven (:data:`WORLDS`)."""
    network_sha256: str
    """:func:`network_digest` of the network it was measured on."""
    approaches: tuple[tuple[str, ...], ...]
    """The SUMO edge chain of every approach, in the graph's order (a file for another reading of
    the network is refused)."""
    counts: Counts
    discretization: dict
    """The :class:`AVConfig` fields the counts depend on (:func:`discretization`); a file is
    refused for another discretization."""
    config: CalibrationConfig = field(default_factory=CalibrationConfig)
    run: dict = field(default_factory=dict)
    """How it was measured: seed, episodes, decision periods, seconds, the world's settings."""

    def dynamics(self, graph: RoadGraph) -> Dynamics:
        dyn = estimate(self.counts, graph, self.config)
        return Dynamics(**{**dyn.__dict__, "source": f"{self.world} calibration {self.network_sha256[:12]}"})

    def to_json(self, graph: RoadGraph) -> dict:
        """The file's content: a header, then one record per approach with each rate and the
        counts behind it."""
        dyn = estimate(self.counts, graph, self.config)
        classes, names = approach_class(graph)
        rates = _rate_table(dyn)
        records = []
        for k, chain in enumerate(self.approaches):
            rec = {
                "approach": k,
                "edges": list(chain),
                "junction": graph.junction_ids[int(graph.to_junction[k])],
                "class": names[int(classes[k])],
                "foes": float(graph.foes[k]),
            }
            for name in (*RATES, *SIGNAL_RATES, "hold"):
                c = getattr(self.counts, name)[k]
                rec[name] = {"rate": float(rates[name][k]), "trials": float(c[0]), "events": float(c[1])}
            for name in PER_LEVEL:
                rate, c = getattr(dyn, name)[k], getattr(self.counts, name)[k]
                rec[name] = [
                    {"level": r, "rate": float(rate[r]), "trials": float(c[r, 0]), "events": float(c[r, 1])}
                    for r in range(1, c.shape[0])
                ]
            c = self.counts.pace[k]
            pace = np.ones(c.shape[:2]) if dyn.pace is None else dyn.pace[k]
            rec["pace"] = [
                {
                    "start": a,
                    "reached": r,
                    "rate": float(pace[a, r]),
                    "rule_bins": float(c[a, r, 0]),
                    "bins": float(c[a, r, 1]),
                }
                for a in range(c.shape[0])
                for r in range(c.shape[1])
            ]
            c = self.counts.arrival[k]
            held = np.zeros(c.shape[:1] + c.shape[2:3]) if dyn.arrival is None else dyn.arrival[k]
            rec["arrival"] = [
                {
                    "obstructed": o,
                    "start": a,
                    "commanded": r,
                    "rate": float(held[o, r]),
                    "expected": float(c[o, a, r, 0]),
                    "kept": float(c[o, a, r, 1]),
                }
                for o in range(2)
                for a in range(c.shape[1])
                for r in range(1, c.shape[2])
            ]
            rec["speed"] = [
                {
                    "context": context,
                    "commanded": c,
                    "periods": self.counts.speed[k, i, c, : c + 1].tolist(),
                    "rate": dyn.speed[k, i, c, : c + 1].tolist(),
                }
                for i, context in enumerate(SPEED_CONTEXTS)
                for c in range(self.counts.speed.shape[-1])
            ]
            if dyn.speed_from is not None:
                ns = self.counts.speed.shape[-1]
                rec["speed_from"] = [
                    {
                        "context": context,
                        "start": s,
                        "commanded": c,
                        "periods": self.counts.speed_from[k, i, s, c, : c + 1].tolist(),
                        "rate": dyn.speed_from[k, i, s, c, : c + 1].tolist(),
                    }
                    for i, context in enumerate(SPEED_CONTEXTS)
                    for s in range(ns)
                    for c in range(ns)
                ]
            records.append(rec)
        return {
            "format": FORMAT,
            "version": VERSION,
            "world": self.world,
            "network_sha256": self.network_sha256,
            "discretization": self.discretization,
            "estimator": {f.name: getattr(self.config, f.name) for f in fields(self.config)},
            "run": self.run,
            "approaches": records,
        }

    def save(self, path: str | os.PathLike[str], graph: RoadGraph) -> None:
        from av_clpf.files import write_json  # atomic

        write_json(Path(path), self.to_json(graph))


def _rate_table(dyn: Dynamics) -> dict[str, np.ndarray]:
    return {
        "entry": dyn.entry,
        "start": dyn.start,
        **{
            f"{kind}_{name}": getattr(dyn, kind)[:, i]
            for kind in ("appear", "clear")
            for i, name in enumerate(CONTEXTS)
        },
        "turns_red": dyn.signal[:, 0],
        "turns_green": dyn.signal[:, 1],
        "hold": dyn.hold,
    }


def load_calibration(
    path: str | os.PathLike[str], graph: RoadGraph, network_sha256: str, av: AVConfig
) -> Calibration:
    """Read and check a calibration file against the network it is for; InputError (one line) if
    it is damaged, of another format, of another network, or its rates do not follow from its
    counts."""
    path = Path(path)
    where = os.fspath(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"{where}: not a readable calibration file ({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(f"{where}: not an av-clpf calibration file (no format {FORMAT!r})")
    version = data.get("version")
    if version not in READABLE_VERSIONS:
        raise InputError(
            f"{where}: calibration format version {version!r}, expected one of {list(READABLE_VERSIONS)}"
        )
    counted = tuple(r for r in RATES if version >= 2 or r not in LINE_RATES)  # version 1: no line
    if data.get("network_sha256") != network_sha256:
        raise InputError(
            f"{where}: a calibration of another network (sha256 {str(data.get('network_sha256'))[:12]}, "
            f"this network {network_sha256[:12]})"
        )
    if data.get("discretization") != discretization(av):
        raise InputError(
            f"{where}: a calibration for another discretization ({data.get('discretization')}); this "
            f"scenario has {discretization(av)}"
        )
    if data.get("world") not in WORLDS:
        raise InputError(f"{where}: unknown world {data.get('world')!r} (expected {' or '.join(WORLDS)})")
    try:
        config = CalibrationConfig(**data["estimator"])
        records = data["approaches"]
        if len(records) != graph.num_approaches:
            raise InputError(f"{where}: {len(records)} approaches, the network has {graph.num_approaches}")
        ns = len(av.speed_levels)
        counts = Counts.zeros(graph.num_approaches, ns)
        for k, rec in enumerate(records):
            if tuple(rec["edges"]) != graph.approach_edges[k]:
                want = list(graph.approach_edges[k])
                raise InputError(f"{where}: approach {k} is {rec['edges']}, not {want} (another network?)")
            for name in (*counted, *SIGNAL_RATES, "hold"):
                getattr(counts, name)[k] = (float(rec[name]["trials"]), float(rec[name]["events"]))
            for name in PER_LEVEL:  # none in a file made before they were counted
                for r in rec.get(name, ()):
                    trials, events = float(r["trials"]), float(r["events"])
                    getattr(counts, name)[k, _level(r["level"], ns)] = (trials, events)
            if version >= 2 and len(rec["pace"]) != ns * ns:
                raise ValueError(f"approach {k}: {len(rec['pace'])} pace records")
            for r in rec["pace"] if version >= 2 else ():  # none in a version-1 file
                a, b = _level(r["start"], ns), _level(r["reached"], ns)
                counts.pace[k, a, b] = (float(r["rule_bins"]), float(r["bins"]))
            if version >= 3 and len(rec["arrival"]) != 2 * ns * (ns - 1):
                raise ValueError(f"approach {k}: {len(rec['arrival'])} arrival records")
            seen = set()
            for r in rec["arrival"] if version >= 3 else ():  # none before version 3
                o, a, b = _level(r["obstructed"], 2), _level(r["start"], ns), _level(r["commanded"], ns)
                if b == 0 or (o, a, b) in seen:
                    raise ValueError(f"approach {k}: arrival record {(o, a, b)} (commanded 0, or twice)")
                seen.add((o, a, b))
                counts.arrival[k, o, a, b] = (float(r["expected"]), float(r["kept"]))
            speed = {(r["context"], int(r["commanded"])): r for r in rec["speed"]}
            if len(speed) != len(SPEED_CONTEXTS) * ns:
                raise ValueError(f"approach {k}: {len(speed)} speed records")
            for i, context in enumerate(SPEED_CONTEXTS):
                for c in range(ns):
                    counts.speed[k, i, c, : c + 1] = np.asarray(speed[context, c]["periods"], np.float64)
            for r in rec.get("speed_from", ()):  # none in a file made before it was counted
                i = SPEED_CONTEXTS.index(r["context"])
                s, c = _level(r["start"], ns), _level(r["commanded"], ns)
                counts.speed_from[k, i, s, c, : c + 1] = np.asarray(r["periods"], np.float64)
        run = dict(data.get("run", {}))
        world = str(data["world"])
        grid = discretization(av)
        calibration = Calibration(world, network_sha256, graph.approach_edges, counts, grid, config, run)
        dyn = estimate(counts, graph, config)
        rates = _rate_table(dyn)
        for k, rec in enumerate(records):
            stored = {name: [float(rec[name]["rate"])] for name in (*counted, *SIGNAL_RATES, "hold")}
            wanted = {name: [float(rates[name][k])] for name in stored}
            for name in PER_LEVEL:
                for r in rec.get(name, ()):
                    stored[f"{name}, level {r['level']}"] = [float(r["rate"])]
                    wanted[f"{name}, level {r['level']}"] = [float(getattr(dyn, name)[k, int(r["level"])])]
            for r in rec["pace"] if version >= 2 else ():
                a, b = int(r["start"]), int(r["reached"])
                stored[f"pace {a} -> {b}"] = [float(r["rate"])]
                wanted[f"pace {a} -> {b}"] = [1.0 if dyn.pace is None else float(dyn.pace[k, a, b])]
            for r in rec["arrival"] if version >= 3 else ():
                o, b = int(r["obstructed"]), int(r["commanded"])
                name = f"arrival, obstructed {o}, from {r['start']}, commanded {b}"
                stored[name] = [float(r["rate"])]
                wanted[name] = [0.0 if dyn.arrival is None else float(dyn.arrival[k, o, b])]
            for r in rec["speed"]:
                i, c = SPEED_CONTEXTS.index(r["context"]), int(r["commanded"])
                stored[f"speed {r['context']}, commanded {c}"] = [float(v) for v in r["rate"]]
                wanted[f"speed {r['context']}, commanded {c}"] = dyn.speed[k, i, c, : c + 1].tolist()
            for r in rec.get("speed_from", ()):
                i, s, c = SPEED_CONTEXTS.index(r["context"]), int(r["start"]), int(r["commanded"])
                name = f"speed {r['context']}, from {s}, commanded {c}"
                stored[name] = [float(v) for v in r["rate"]]
                wanted[name] = [] if dyn.speed_from is None else dyn.speed_from[k, i, s, c, : c + 1].tolist()
            for name, values in stored.items():
                if len(values) != len(wanted[name]) or not np.allclose(
                    values, wanted[name], rtol=1e-9, atol=1e-12
                ):
                    raise InputError(
                        f"{where}: approach {k} {name} rate {values} does not follow from its counts "
                        f"({np.round(wanted[name], 6).tolist()}); the file is damaged"
                    )
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"{where}: damaged calibration file ({type(exc).__name__}: {exc})") from None
    if not all(np.all(np.isfinite(getattr(counts, f.name))) for f in fields(counts)):
        raise InputError(f"{where}: damaged calibration file (counts that are not finite)")
    return calibration


def _level(value, num_speeds: int) -> int:
    """A speed level read from a file: an int in [0, num_speeds), else ValueError (damaged)."""
    level = int(value)
    if not 0 <= level < num_speeds or level != value:
        raise ValueError(f"speed level {value!r} outside 0..{num_speeds - 1}")
    return level


# -- where calibrations are found -----------------------------------------------------------------
def cache_dir() -> Path:
    """The user's calibration cache: ``$AV_CLPF_CACHE``, else ``$XDG_CACHE_HOME/av-clpf``, else
    ``~/.cache/av-clpf``; calibrations go to its ``calibration/`` folder."""
    root = os.environ.get("AV_CLPF_CACHE")
    if root:
        return Path(root) / "calibration"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "av-clpf" / "calibration"


def calibration_name(network_sha256: str, world: str, label: str = "network") -> str:
    """File name of a network's calibration from a world: ``LABEL.SHA.WORLD.json``, found by the
    network's content (the SHA part), ``label`` only for people (e.g. the network's stem)."""
    return f"{label}.{network_sha256[:DIGEST_CHARS]}.{world}.json"


def bundled_dir() -> Path:
    """Where the bundled networks' calibrations are: ``scenarios/av/calibration/``."""
    from av_clpf.scenarios import scenarios_root

    return scenarios_root() / "av" / "calibration"


def find_calibration(network_sha256: str, world: str) -> Path | None:
    """The calibration of a network (by content) from a world: bundled, else cached, else None."""
    pattern = f"*.{network_sha256[:DIGEST_CHARS]}.{world}.json"
    for folder in (bundled_dir(), cache_dir()):
        found = sorted(folder.glob(pattern)) if folder.is_dir() else []
        if found:
            return found[0]
    return None


__all__ = [
    "CONTEXTS",
    "WORLDS",
    "Calibration",
    "CalibrationConfig",
    "Counts",
    "Dynamics",
    "approach_class",
    "bundled_dir",
    "cache_dir",
    "calibration_name",
    "default_dynamics",
    "discretization",
    "estimate",
    "find_calibration",
    "load_calibration",
    "network_digest",
    "obstruction_probability",
    "pooled_ratio",
]
