"""Calibration of the AV MDP's dynamics: the MDP follows a calibration's counts, counting inverts
the MDP, files round-trip and bad ones are refused, ``run`` calibrates a user network once."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from av_clpf.errors import InputError
from av_clpf.road import load_environment
from av_clpf.road.calibration import (
    CONTEXTS,
    LINE,
    LINE_RATES,
    MOVING,
    RATES,
    SIGNAL_RATES,
    STANDING,
    Calibration,
    CalibrationConfig,
    Counts,
    count_transitions,
    discretization,
    estimate,
    load_calibration,
    network_digest,
)
from av_clpf.road.discretize import AVConfig
from av_clpf.road.domain import NONE, environment_from_graph, resolve_calibration
from av_clpf.road.mdp import canonical_direction, new_speed, speed_context, zone_start
from av_clpf.scenarios import resolve
from av_clpf.worlds.grounding import Grounding

NET = "crossing"  # one signalised crossing, 3,840 states: every kind of rate, cheap to build


@pytest.fixture(scope="module")
def base():
    return load_environment(NET, calibration=NONE)


def random_counts(rng: np.random.Generator, num_approaches: int) -> Counts:
    counts = Counts.zeros(num_approaches, 3)
    for f in fields(Counts):
        c = getattr(counts, f.name)
        if f.name in ("speed", "speed_from"):  # periods per (context, [start,] commanded, reached)
            c[...] = np.tril(rng.integers(0, 60, c.shape)) * (rng.random(c.shape[:-2] + (1, 1)) < 0.8)
            continue
        if f.name == "pace":  # (rule bins, bins advanced) per (start, reached): ratios of 0.5-1.5
            c[..., 0] = rng.integers(0, 300, c.shape[:-1])
            c[..., 1] = np.round(c[..., 0] * rng.uniform(0.5, 1.5, c.shape[:-1]), 1)
            continue
        if f.name == "arrival":  # (expected arrivals F, kept K) per (o, start, commanded > 0): of the
            # zone periods that end obstructed (N, O reached the command), F <= N, K <= O F / N
            for o in (0, 1):
                cell = counts.speed_from[:, 2 + 2 * o, :, 1:, :]  # [E, start, commanded, reached]
                n = cell.sum(axis=-1)
                kept_c = np.take_along_axis(cell, np.arange(1, 3)[None, None, :, None], axis=-1)[..., 0]
                c[:, o, :, 1:, 0] = n * rng.uniform(0.1, 0.6, n.shape)
                share = np.where(n > 0, c[:, o, :, 1:, 0] / np.maximum(n, 1), 0)
                c[:, o, :, 1:, 1] = np.floor(kept_c * share * rng.uniform(0.2, 0.8, n.shape))
            continue
        if f.name in ("dwell", "overshoot"):  # per level reached (at the start); none at level 0
            c[:, 1:, 0] = rng.integers(0, 400, c[:, 1:, 0].shape)
            c[:, 1:, 1] = np.floor(c[:, 1:, 0] * rng.random(c[:, 1:, 0].shape))
            continue
        c[:, 0] = rng.integers(0, 400, num_approaches)
        c[:, 1] = np.floor(c[:, 0] * rng.random(num_approaches))
    counts.speed[...] = counts.speed_from.sum(axis=2)  # the same periods, as a world's counts are
    return counts


def calibration_of(env, counts: Counts, world: str = "sumo", config: CalibrationConfig | None = None):
    m = env.meta
    return Calibration(
        world,
        network_digest(m.network_file),
        m.graph.approach_edges,
        counts,
        discretization(m.config),
        config or CalibrationConfig(),
        {"seed": 0},
    )


def o_probability(env, states: np.ndarray, actions: np.ndarray, same_approach: bool = False) -> np.ndarray:
    """P(o' = 1 | s, a) of the MDP, summed over the successor slots (``same_approach``: given
    that the successor is on the pair's approach)."""
    t = env.mdp.transitions
    succ, prob = t.successors[states, actions], t.probabilities[states, actions]
    _, e_next, o_next, *_ = (v.reshape(succ.shape) for v in env.meta.layout.decode(succ.reshape(-1)))
    if same_approach:
        prob = prob * (e_next == env.meta.layout.decode(states)[1][:, None])
        prob = prob / np.maximum(prob.sum(axis=1, keepdims=True), 1e-300)
    return (prob * (o_next == 1)).sum(axis=1)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**31 - 1), strength=st.sampled_from([0.5, 20.0, 1000.0]))
def test_the_mdp_follows_the_rates_of_a_calibrations_counts(base, seed, strength):
    """Property: for any counts, every o transition of the calibrated MDP has the probability
    that the pooled estimate of those counts gives (entry, appear and clear in the three contexts)."""
    m = base.meta
    counts = random_counts(np.random.default_rng(seed), m.graph.num_approaches)
    cal = calibration_of(base, counts, config=CalibrationConfig(prior_strength=strength))
    dyn = cal.dynamics(m.graph)
    config = replace(m.config, pace=True)
    env = environment_from_graph(m.graph, config, base.name, {"network_file": m.network_file}, dyn)
    s, a = env.all_pairs()
    _, e, o, _, sp, x = m.layout.decode(s)
    s_new = new_speed(sp, a % 4, m.config)
    zone, line = zone_start(m.config), m.layout.num_positions - 1
    stays = (s_new == 0) | (x < line)  # no crossing: the successors stay on the approach
    # (but a stop at the line from a moving start may roll over it, line_roll: o is the
    # approach's process on the successors that stay)
    got = o_probability(env, s, a, same_approach=True)
    standing = (x == line) & (sp == 0) & (s_new == 0)
    ctx = np.where(standing, STANDING, np.where(x == line, LINE, MOVING))
    inside = stays & (x >= zone)
    # every successor of an in-zone pair is in the zone (positions only move forward)
    want = np.where(o == 1, 1.0 - dyn.clear[e, ctx], dyn.appear[e, ctx])
    assert np.allclose(got[inside], want[inside], atol=1e-12)
    # entering the zone: successors in the zone see o = 1 with the entry rate, before it never
    entering = stays & (x < zone)
    t = env.mdp.transitions
    succ, prob = t.successors[s[entering], a[entering]], t.probabilities[s[entering], a[entering]]
    _, _, o2, _, _, xs = m.layout.decode(succ.reshape(-1))
    o2, xs = o2.reshape(succ.shape), xs.reshape(succ.shape)
    in_zone = (xs >= zone) & (prob > 0)
    p_in = (prob * in_zone).sum(axis=1)
    p_obs = (prob * in_zone * (o2 == 1)).sum(axis=1)
    has = p_in > 0
    assert np.allclose(p_obs[has] / p_in[has], dyn.entry[e[entering][has]], atol=1e-12)
    assert not (o2[~in_zone & (prob > 0)] == 1).any()
    # arriving in the stop-line bin at the commanded level c > 0 from the zone with o = 1 after
    # the step: held back to c - 1 with the calibrated arrival probability (against the same
    # model without the hold, which the checks of the level reached and the pace below read)
    assert dyn.arrival is not None
    env.mdp.check()  # every row a distribution, the human's brake's too
    assert np.allclose(env.meta.road.intervention.probabilities.sum(axis=-1), 1.0, atol=1e-9)
    unheld = environment_from_graph(
        m.graph, replace(config, arrival_hold=False), base.name, {"network_file": m.network_file}, dyn
    )
    zone_pairs = (x >= zone) & (x < line) & (s_new > 0)
    masses = []
    for model in (env, unheld):
        tt = model.mdp.transitions
        succ, prob = (
            tt.successors[s[zone_pairs], a[zone_pairs]],
            tt.probabilities[s[zone_pairs], a[zone_pairs]],
        )
        _, e2, o2, _, sp2, x2 = (v.reshape(succ.shape) for v in m.layout.decode(succ.reshape(-1)))
        arrived = (e2 == e[zone_pairs][:, None]) & (x2 == line) & (o2 == 1)
        c = s_new[zone_pairs][:, None]
        masses.append(
            [(prob * arrived * (sp2 == c)).sum(axis=1), (prob * arrived * (sp2 == c - 1)).sum(axis=1)]
        )
    (kept, below), (full, below_unheld) = masses
    h = dyn.arrival[e[zone_pairs], o[zone_pairs], s_new[zone_pairs]]
    assert (full > 1e-6).sum() > 50 and (h > 0.01).sum() > 50  # the property is exercised
    assert np.allclose(kept, full * (1 - h), atol=1e-12) and np.allclose(
        below, below_unheld + full * h, atol=1e-12
    )
    # the level reached is the calibrated P(reached | commanded) of the pair's context: before the
    # zone the successors' speed marginal; in the zone, given the obstruction after the step
    t = unheld.mdp.transitions
    for part, given_o in ((x < zone, False), ((x >= zone) & (x < line), True)):
        succ, prob = t.successors[s[part], a[part]], t.probabilities[s[part], a[part]]
        _, _, o2b, _, sp2, _ = (v.reshape(succ.shape) for v in m.layout.decode(succ.reshape(-1)))
        for o_to in (0, 1) if given_o else (0,):
            ctx_b = speed_context(x[part], o[part], o_to, m.config)
            cond = (o2b == o_to) if given_o else np.ones_like(o2b, bool)
            p_o = (prob * cond).sum(axis=1)
            has = p_o > 1e-9
            for r in range(m.layout.num_speeds):
                got_r = (prob * (sp2 == r) * cond).sum(axis=1)[has] / p_o[has]
                if m.config.line_roll:  # by the level at the start too
                    want_r = dyn.speed_from[e[part], ctx_b, sp[part], s_new[part], r][has]
                else:
                    want_r = dyn.speed[e[part], ctx_b, s_new[part], r][has]
                assert np.allclose(got_r, want_r, atol=1e-9)
    # before the line (past x = 0) the expected bins advanced at each level reached are the
    # motion rule's times the calibrated pace of (start, reached), stochastically rounded
    part = (x > 0) & (x < line)
    succ, prob = t.successors[s[part], a[part]], t.probabilities[s[part], a[part]]
    _, e2, _, _, sp2, x2 = (v.reshape(succ.shape) for v in m.layout.decode(succ.reshape(-1)))
    prob = prob * (e2 == e[part][:, None])
    v = np.asarray(m.config.speed_levels)
    length = (m.graph.length / m.layout.num_positions)[e[part]]
    for r in range(m.layout.num_speeds):
        p_r = (prob * (sp2 == r)).sum(axis=1)
        has = p_r > 1e-9
        got_r = (prob * (sp2 == r) * (x2 - x[part][:, None])).sum(axis=1)[has] / p_r[has]
        rule = m.config.decision_period * 0.5 * (v[sp[part]] + v[r]) / length
        b = (dyn.pace[e[part], sp[part], r] * rule)[has]
        k0, xp = np.floor(b), x[part][has]
        want_r = (1 - (b - k0)) * np.minimum(xp + k0, line) + (b - k0) * np.minimum(xp + k0 + 1, line) - xp
        assert np.allclose(got_r, want_r, atol=1e-9), r
    # by default (AVConfig.pace off) the motion is the rule's whatever the calibration's pace
    plain = environment_from_graph(m.graph, m.config, base.name, {"network_file": m.network_file}, dyn)
    unpaced = replace(dyn, pace=None)
    ref = environment_from_graph(m.graph, m.config, base.name, {"network_file": m.network_file}, unpaced)
    assert np.array_equal(plain.mdp.transitions.probabilities, ref.mdp.transitions.probabilities)
    assert np.array_equal(plain.mdp.transitions.successors, ref.mdp.transitions.successors)
    assert plain.max_steps == ref.max_steps
    # and the rates are the pooled estimate of the counts, clipped where structure allows
    again = estimate(counts, m.graph, cal.config)
    assert np.array_equal(again.appear, dyn.appear) and np.array_equal(again.clear, dyn.clear)
    assert (dyn.entry[m.graph.foes <= 0] == 0).all() and (dyn.appear[m.graph.foes <= 0] == 0).all()


def test_counting_the_mdps_own_transitions_recovers_its_rates(base):
    """Counting (what ``calibrate`` does to a world) applied to the MDP itself gives back the
    MDP's rates: 200,000 sampled periods of random valid actions, a negligible prior."""
    m = base.meta
    rng = np.random.default_rng(3)
    counts = random_counts(rng, m.graph.num_approaches)
    truth = calibration_of(base, counts).dynamics(m.graph)

    def counted(**flags) -> tuple[Counts, object]:
        config = replace(m.config, line_dwell=True, line_roll=True, **flags)
        env = environment_from_graph(m.graph, config, base.name, {"network_file": m.network_file}, truth)
        mask = env.mdp.action_mask & ~env.mdp.terminal[:, None]
        live = np.flatnonzero(mask.any(axis=1))
        states = rng.choice(live, 200_000)
        actions = np.where(mask[states], rng.random((len(states), mask.shape[1])), -1).argmax(axis=1)
        nxt = env.mdp.transitions.sample(states, actions, rng)
        cmd = new_speed(m.layout.decode(states)[4], actions % 4, m.config)
        seen = count_transitions(m.graph, m.config, m.layout, states, cmd, nxt, np.zeros(len(states), bool))
        return seen, estimate(seen, m.graph, CalibrationConfig(prior_strength=1e-6))

    seen, est = counted(pace=True)

    def close(got, want, trials, what):  # within 4 binomial standard errors
        ok = trials >= 200
        assert ok.sum() >= 2, what
        se = np.sqrt(want[ok] * (1 - want[ok]) / trials[ok])
        assert (np.abs(got[ok] - want[ok]) <= 4 * se + 1e-3).all(), what

    for i, c in enumerate(CONTEXTS):
        close(est.appear[:, i], truth.appear[:, i], getattr(seen, f"appear_{c}")[:, 0], f"appear {c}")
        close(est.clear[:, i], truth.clear[:, i], getattr(seen, f"clear_{c}")[:, 0], f"clear {c}")
    for i, name in enumerate(SIGNAL_RATES):
        close(est.signal[:, i], truth.signal[:, i], getattr(seen, name)[:, 0], name)
    close(est.entry, truth.entry, seen.entry[:, 0], "entry")
    levels = [r for r in (1, 2) if (seen.dwell[:, r, 0] >= 200).sum() >= 2]  # what the crossing shows
    assert levels
    for r in levels:
        close(est.dwell[:, r], truth.dwell[:, r], seen.dwell[:, r, 0], f"dwell {r}")
    levels = [s for s in (1, 2) if (seen.overshoot[:, s, 0] >= 200).sum() >= 2]
    assert levels
    for s in levels:
        close(est.overshoot[:, s], truth.overshoot[:, s], seen.overshoot[:, s, 0], f"overshoot {s}")
    # held back on arriving: one rate per (o at the start, command), pooled; counted by the
    # motion rule without the pace (AVConfig.pace off, the default)
    unpaced_seen, unpaced = counted(pace=False)
    for o in (0, 1):
        for c in (1, 2):
            trials = np.full(m.graph.num_approaches, unpaced_seen.arrival[:, o, :, c, 0].sum())
            close(unpaced.arrival[:, o, c], truth.arrival[:, o, c], trials, f"arrival {o} {c}")
    bins = seen.pace[..., 0]  # [E, start, reached]: the rule's bins counted, ratio within 0.1
    ok = bins >= 1000
    assert ok.sum() >= 4
    assert (np.abs(est.pace[ok] - truth.pace[ok]) <= 0.1).all(), "pace"
    # line_roll's speed reached [E, context, start, commanded] (before the hold on arriving, which
    # the estimate takes out by the motion rule without the pace)
    n = unpaced_seen.speed_from.sum(axis=-1)
    for c in (1, 2):
        for r in range(c + 1):
            got, want = unpaced.speed_from[..., c, r].ravel(), truth.speed_from[..., c, r].ravel()
            close(got, want, n[..., c].ravel(), f"speed from the start level, commanded {c}, reached {r}")


def test_the_dwell_at_the_line_follows_the_calibration_only_with_line_dwell(base):
    """Leaving the stop-line bin at a level reached above 0, the MDP stays short of the line with
    the approach's calibrated dwell when ``line_dwell`` is on (else it crosses: the transitions
    are bit for bit those of the same calibration without dwell); the dwell adds to the cap.
    ``line_dwell`` alone uses neither ``overshoot`` nor ``speed_from`` (``line_roll`` does)."""
    m = base.meta
    original = replace(m.config, line_dwell=False, line_roll=False)  # the MDP's original motion
    counts = random_counts(np.random.default_rng(5), m.graph.num_approaches)
    dyn = calibration_of(base, counts).dynamics(m.graph)
    assert (dyn.dwell[:, 1:] > 0).all() and (dyn.dwell[:, 0] == 0).all()
    info = {"network_file": m.network_file}
    on = environment_from_graph(m.graph, replace(original, line_dwell=True), base.name, info, dyn)
    off = environment_from_graph(m.graph, original, base.name, info, dyn)
    no_dwell = replace(dyn, dwell=np.zeros_like(dyn.dwell))
    plain = environment_from_graph(m.graph, original, base.name, info, no_dwell)
    for name in ("successors", "probabilities"):
        assert np.array_equal(getattr(off.mdp.transitions, name), getattr(plain.mdp.transitions, name))
    assert on.max_steps > off.max_steps == plain.max_steps
    no_roll = replace(dyn, overshoot=np.zeros_like(dyn.overshoot), speed_from=None)
    alone = environment_from_graph(m.graph, replace(original, line_dwell=True), base.name, info, no_roll)
    for name in ("successors", "probabilities"):
        assert np.array_equal(getattr(on.mdp.transitions, name), getattr(alone.mdp.transitions, name))
    assert np.array_equal(on.mdp.action_mask, alone.mdp.action_mask) and on.max_steps == alone.max_steps
    s, a = on.all_pairs()
    _, e, _, _, sp, x = m.layout.decode(s)
    line = m.layout.num_positions - 1
    leaving = (x == line) & (new_speed(sp, a % 4, m.config) > 0)
    assert leaving.sum() > 10
    t = on.mdp.transitions
    succ, prob = t.successors[s[leaving], a[leaving]], t.probabilities[s[leaving], a[leaving]]
    _, e2, _, _, sp2, x2 = (v.reshape(succ.shape) for v in m.layout.decode(succ.reshape(-1)))
    still = (e2 == e[leaving][:, None]) & (x2 == line)
    for r in range(1, m.layout.num_speeds):  # at each level reached (0 waits, calibrated apart)
        p_r = (prob * (sp2 == r)).sum(axis=1)
        has = p_r > 1e-9
        assert has.sum() > 5
        got = (prob * (still & (sp2 == r))).sum(axis=1)[has] / p_r[has]
        assert np.allclose(got, dyn.dwell[e[leaving][has], r], atol=1e-12)
    t = off.mdp.transitions
    succ, prob = t.successors[s[leaving], a[leaving]], t.probabilities[s[leaving], a[leaving]]
    _, e2, _, _, sp2, x2 = (v.reshape(succ.shape) for v in m.layout.decode(succ.reshape(-1)))
    assert not ((e2 == e[leaving][:, None]) & (x2 == line) & (sp2 > 0) & (prob > 0)).any()


def test_line_roll_rolls_stops_over_the_line_and_reaches_speeds_by_the_start_level(base):
    """With ``line_roll`` (and ``line_dwell``), a stop in the stop-line bin from a moving start
    ends past the line, at x = 0 and speed 0 of the approach its direction leads into, with the
    approach's overshoot at the start level, and its direction is chosen; before the zone the
    level reached follows ``speed_from`` at the start level. Without it (``line_dwell`` alone or
    neither; and for the human's brake) it stops at the line, only the canonical direction is
    valid, and the level reached follows ``speed``; the world's grounding rolls exactly where the
    MDP does."""
    m = base.meta
    counts = random_counts(np.random.default_rng(7), m.graph.num_approaches)
    dyn = calibration_of(base, counts).dynamics(m.graph)
    assert (dyn.overshoot[:, 1:] > 0).all() and (dyn.overshoot[:, 0] == 0).all()
    info = {"network_file": m.network_file}
    line = m.layout.num_positions - 1
    for dwell, roll in ((True, True), (True, False), (False, False)):
        config = replace(m.config, line_dwell=dwell, line_roll=roll)
        env = environment_from_graph(m.graph, config, base.name, info, dyn)
        s, a = env.all_pairs()
        _, e, _, _, sp, x = m.layout.decode(s)
        stop = (x == line) & (sp > 0) & (new_speed(sp, a % 4, m.config) == 0)
        assert stop.sum() > 10
        t = env.mdp.transitions
        succ, prob = t.successors[s[stop], a[stop]], t.probabilities[s[stop], a[stop]]
        _, e2, _, _, sp2, x2 = (v.reshape(succ.shape) for v in m.layout.decode(succ.reshape(-1)))
        into = m.graph.movements[e[stop], a[stop] // 4]
        rolled = ((e2 == into[:, None]) & (x2 == 0) & (sp2 == 0) & (prob > 0)).any(axis=1)
        p_roll = (prob * (e2 != e[stop][:, None])).sum(axis=1)
        want = dyn.overshoot[e[stop], sp[stop]] if roll else 0.0
        assert np.allclose(p_roll, want, atol=1e-12)
        assert rolled.all() if roll else not rolled.any()
        # the direction of a stop: toward the goal with line_roll (not only the canonical one),
        # the canonical one without
        canonical = a[stop] // 4 == canonical_direction(m.graph.movements)[e[stop]]
        assert (into >= 0).all() and (~canonical).any() if roll else canonical.all()
        ground = Grounding(env)
        assert all(ground.may_roll(int(i), int(j)) == roll for i, j in zip(s[stop], a[stop], strict=True))
        before = x < zone_start(m.config)
        succ, prob = t.successors[s[before], a[before]], t.probabilities[s[before], a[before]]
        sp2 = m.layout.decode(succ.reshape(-1))[4].reshape(succ.shape)
        c = new_speed(sp[before], a[before] % 4, m.config)
        table = dyn.speed_from[e[before], 0, sp[before]] if roll else dyn.speed[e[before], 0]
        for r in range(m.layout.num_speeds):
            assert np.allclose((prob * (sp2 == r)).sum(axis=1), table[np.arange(len(c)), c, r], atol=1e-12)
        h = env.meta.road.intervention
        _, eh, _, _, _, _ = m.layout.decode(h.successors[s[stop], 0].reshape(-1))
        assert (
            (eh.reshape(-1, h.successors.shape[-1]) == e[stop][:, None]) | (h.probabilities[s[stop], 0] == 0)
        ).all()


def test_a_calibration_without_dwell_counts_loads_but_not_for_line_dwell(base, tmp_path):
    """A file made before the dwell was counted (no ``dwell`` records) loads with no dwell, and
    is refused where ``line_dwell`` needs it; one made before the overshoot or the start-level
    speed were counted (every bundled file) serves ``line_dwell`` alone and is refused where
    ``line_roll`` needs them."""
    m = base.meta
    original = replace(m.config, line_dwell=False, line_roll=False)  # the MDP's original motion
    path = tmp_path / "old.json"

    def without(*records: str, version: int | None = None) -> None:
        """A calibration file at ``path`` whose approaches lack ``records`` (of ``version``)."""
        counts = random_counts(np.random.default_rng(6), m.graph.num_approaches)
        for record in records:  # its rates made without them
            getattr(counts, record)[...] = 0
        calibration_of(base, counts).save(path, m.graph)
        data = json.loads(path.read_text())
        for rec in data["approaches"]:
            for record in records:
                rec.pop(record, None)
        data["version"] = version or data["version"]
        path.write_text(json.dumps(data))

    without("dwell")
    back = load_calibration(path, m.graph, network_digest(m.network_file), m.config)
    assert (back.counts.dwell == 0).all() and (back.dynamics(m.graph).dwell == 0).all()
    dyn, found = resolve_calibration(m.graph, Path(m.network_file), original, path)
    assert found == path and (dyn.dwell == 0).all()
    with pytest.raises(InputError, match="dwell"):
        resolve_calibration(m.graph, Path(m.network_file), replace(original, line_dwell=True), path)
    # one without overshoot counts (dwell counted): line_dwell alone takes it, line_roll refuses it
    rolls = replace(original, line_dwell=True, line_roll=True)
    without("overshoot")
    back = load_calibration(path, m.graph, network_digest(m.network_file), m.config)
    assert (back.counts.overshoot == 0).all() and (back.dynamics(m.graph).overshoot == 0).all()
    dyn, found = resolve_calibration(m.graph, Path(m.network_file), replace(original, line_dwell=True), path)
    assert found == path and (dyn.dwell[:, 1:] > 0).all()
    with pytest.raises(InputError, match="rolling over the stop line.*line_roll needs.*av-clpf calibrate"):
        resolve_calibration(m.graph, Path(m.network_file), rolls, path)
    # one without the speed reached by the start level (made before the arrival hold): the same
    without("speed_from", "arrival", version=2)
    back = load_calibration(path, m.graph, network_digest(m.network_file), m.config)
    assert (back.counts.speed_from == 0).all() and back.dynamics(m.graph).speed_from is None
    dyn, found = resolve_calibration(m.graph, Path(m.network_file), replace(original, line_dwell=True), path)
    assert found == path and (dyn.dwell[:, 1:] > 0).all()
    with pytest.raises(InputError, match="level at the start.*line_roll needs.*av-clpf calibrate"):
        resolve_calibration(m.graph, Path(m.network_file), rolls, path)
    # with both counted, line_roll takes the file
    calibration_of(base, random_counts(np.random.default_rng(6), m.graph.num_approaches)).save(path, m.graph)
    dyn, found = resolve_calibration(m.graph, Path(m.network_file), rolls, path)
    assert found == path and (dyn.overshoot[:, 1:] > 0).all() and dyn.speed_from is not None


def test_line_roll_needs_line_dwell_and_both_are_scenario_bools(tmp_path):
    """Both are on by default; ``line_roll`` without ``line_dwell`` is refused (one line naming
    both), in AVConfig and from a scenario TOML's ``[config]``, which takes both as booleans only."""
    assert AVConfig().line_dwell is True and AVConfig().line_roll is True
    with pytest.raises(ValueError, match="^line_roll needs line_dwell"):
        AVConfig(line_dwell=False)
    off = AVConfig().with_overrides({"line_dwell": False, "line_roll": False}, "t.toml")
    assert off.line_dwell is False and off.line_roll is False
    assert AVConfig().with_overrides({"line_roll": False}, "t.toml").line_dwell is True
    with pytest.raises(InputError, match="line_roll needs line_dwell"):
        AVConfig().with_overrides({"line_dwell": False}, "t.toml")
    with pytest.raises(InputError, match="'line_roll' must be true or false"):
        AVConfig().with_overrides({"line_roll": 1}, "t.toml")
    net = Path(__file__).resolve().parents[1] / "scenarios" / "av" / f"{NET}.net.xml.gz"
    scenario = tmp_path / "roll.toml"
    scenario.write_text(f'network = "{net}"\ncalibration = "none"\n[config]\nline_dwell = false\n')
    with pytest.raises(InputError, match="line_roll needs line_dwell"):
        load_environment(scenario)


def test_a_calibration_file_round_trips(base, tmp_path):
    m = base.meta
    cal = calibration_of(base, random_counts(np.random.default_rng(1), m.graph.num_approaches))
    path = tmp_path / "c.json"
    cal.save(path, m.graph)
    back = load_calibration(path, m.graph, network_digest(m.network_file), m.config)
    for f in fields(Counts):
        assert np.array_equal(getattr(back.counts, f.name), getattr(cal.counts, f.name)), f.name
    assert (back.world, back.network_sha256, back.config, back.run) == (
        cal.world,
        cal.network_sha256,
        cal.config,
        cal.run,
    )
    a, b = cal.dynamics(m.graph), back.dynamics(m.graph)
    for name in ("entry", "start", "appear", "clear", "signal", "hold", "dwell", "speed"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    record = json.loads(path.read_text())["approaches"][0]
    assert set(RATES) <= set(record) and {"trials", "events", "rate"} == set(record["entry"])


def damage(path: Path, how: str) -> None:
    data = json.loads(path.read_text())
    if how == "truncated":
        path.write_text(path.read_text()[:200])
        return
    if how == "rate":
        data["approaches"][1]["appear_moving"]["rate"] += 0.01
    elif how == "network":
        data["network_sha256"] = "0" * 64
    elif how == "approaches":
        data["approaches"].pop()
    elif how == "format":
        data["format"] = "something else"
    elif how == "discretization":
        data["discretization"]["position_bins"] = 9
    elif how == "line":  # a version-2 file without one of the stop-line bin's records
        del data["approaches"][1]["clear_line"]
    elif how == "arrival":  # a version-3 file without its arrival-hold records
        del data["approaches"][1]["arrival"]
    elif how == "arrival level":  # one of them for a command of 0 (there is no level below)
        data["approaches"][1]["arrival"][0]["commanded"] = 0
    elif how == "arrival twice":  # one cell twice (another left out)
        data["approaches"][1]["arrival"][1] = dict(data["approaches"][1]["arrival"][0])
    elif how == "version":
        data["version"] = 4
    elif how == "level":  # a pace record of a speed level the discretization does not have
        data["approaches"][1]["pace"][0]["start"] = 7
    elif how == "negative":  # one that would wrap around to the last level
        data["approaches"][1]["pace"][0]["start"] = -1
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(
    "how",
    [
        "truncated",
        "rate",
        "network",
        "approaches",
        "format",
        "discretization",
        "line",
        "arrival",
        "arrival level",
        "arrival twice",
        "version",
        "level",
        "negative",
    ],
)
def test_a_damaged_or_mismatched_calibration_is_refused(base, tmp_path, how):
    m = base.meta
    path = tmp_path / "c.json"
    calibration_of(base, random_counts(np.random.default_rng(2), m.graph.num_approaches)).save(path, m.graph)
    damage(path, how)
    with pytest.raises(InputError):
        load_calibration(path, m.graph, network_digest(m.network_file), m.config)


def test_a_version_2_file_loads_without_the_hold_on_arriving(base, tmp_path):
    """A file made before the hold on arriving at the line was counted (version 2: no arrival
    records) loads with no hold and every other rate as counted."""
    m = base.meta
    path = tmp_path / "c.json"
    counts = random_counts(np.random.default_rng(6), m.graph.num_approaches)
    held = calibration_of(base, counts).dynamics(m.graph)
    counts.arrival[...] = 0  # not counted before version 3
    cal = calibration_of(base, counts)
    cal.save(path, m.graph)
    data = json.loads(path.read_text())
    data["version"] = 2
    for rec in data["approaches"]:
        del rec["arrival"]
    path.write_text(json.dumps(data))
    back = load_calibration(path, m.graph, network_digest(m.network_file), m.config)
    old, new = back.dynamics(m.graph), cal.dynamics(m.graph)
    assert not back.counts.arrival.any() and old.arrival is None and held.arrival is not None
    for f in fields(old):
        if f.name not in ("arrival", "source"):
            a, b = getattr(old, f.name), getattr(new, f.name)
            assert (a is None and b is None) or np.array_equal(a, b), f.name
    # the hold takes its held arrivals out of the counted levels: the speed reached differs
    assert not np.array_equal(held.speed_from, new.speed_from)


def test_a_version_1_file_loads_with_the_moving_rates_at_the_line(base, tmp_path):
    """A file made before the stop-line bin was counted apart (version 1: no line records, no
    pace; a real one's moving counts include the bin) gives the line the moving rates, everything
    else as counted, and is refused where ``AVConfig.pace`` needs its pace; pace records in a
    version-1 file are not read."""
    m = base.meta
    counts = random_counts(np.random.default_rng(5), m.graph.num_approaches)
    counts.arrival[...] = 0  # not counted before version 3
    path = tmp_path / "c.json"
    cal = calibration_of(base, counts)
    cal.save(path, m.graph)
    data = json.loads(path.read_text())
    data["version"] = 1
    for rec in data["approaches"]:
        for name in LINE_RATES:
            del rec[name]
    path.write_text(json.dumps(data))  # its pace records left in: not read
    back = load_calibration(path, m.graph, network_digest(m.network_file), m.config)
    assert not back.counts.appear_line.any() and not back.counts.clear_line.any()
    old, new = back.dynamics(m.graph), cal.dynamics(m.graph)
    for kind in ("appear", "clear"):
        got, want = getattr(old, kind), getattr(new, kind)
        assert np.array_equal(got[:, LINE], got[:, MOVING]), kind
        assert np.array_equal(got[:, :LINE], want[:, :LINE]), kind
        assert not np.array_equal(want[:, LINE], want[:, MOVING]), kind  # the version-3 file's differ
    # it has no pace: the default motion takes it, AVConfig.pace refuses it
    assert back.dynamics(m.graph).pace is None and new.pace is not None
    dyn, found = resolve_calibration(m.graph, Path(m.network_file), m.config, path)
    assert found == path and np.array_equal(dyn.appear, old.appear)
    with pytest.raises(InputError, match="pace of motion.*pace needs.*av-clpf calibrate"):
        resolve_calibration(m.graph, Path(m.network_file), replace(m.config, pace=True), path)


def av_clpf(*args: str, cache: Path, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, AV_CLPF_CACHE=str(cache))
    return subprocess.run(
        [sys.executable, "-m", "av_clpf", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        timeout=600,
    )


def test_a_damaged_calibration_file_exits_2_with_one_line(base, tmp_path, cli_inline, monkeypatch):
    m = base.meta
    path = tmp_path / "c.json"
    calibration_of(base, random_counts(np.random.default_rng(4), m.graph.num_approaches)).save(path, m.graph)
    damage(path, "rate")
    net = tmp_path / "mine.net.xml.gz"
    shutil.copy(m.network_file, net)
    monkeypatch.setenv("AV_CLPF_CACHE", str(tmp_path))
    done = cli_inline("run", str(net), "--calibration", str(path), "--out", str(tmp_path / "out"))
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "damaged" in lines[0] and str(path) in lines[0]
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "out").exists()


def test_run_on_a_user_network_calibrates_once_and_reuses_the_cache(tmp_path, cli_inline, monkeypatch):
    import gzip

    net = tmp_path / "mine.net.xml.gz"  # a bundled network with a comment: content no calibration has
    xml = gzip.decompress(resolve("av", NET).with_name(f"{NET}.net.xml.gz").read_bytes())
    net.write_bytes(gzip.compress(xml + b"<!-- mine -->\n"))
    cache = tmp_path / "cache"
    args = ["--agent", "ignorant", "--epochs", "0", "--episodes", "50", "--calibration-world", "sumo"]
    args += ["--calibration-periods", "300"]
    first = av_clpf("run", str(net), *args, "--out", str(tmp_path / "a"), cache=cache)
    assert first.returncode == 0, first.stderr
    files = sorted((cache / "calibration").glob("mine.*.sumo.json"))
    assert len(files) == 1 and "calibrating" in first.stderr
    stamp = files[0].stat().st_mtime_ns
    # The rerun through main() in this process (no calibration, so no SUMO here): one interpreter
    # start-up less, and the cache is found by content whatever the process.
    monkeypatch.setenv("AV_CLPF_CACHE", str(cache))
    second = cli_inline("run", str(net), *args, "--out", str(tmp_path / "b"))
    assert second.returncode == 0, second.stderr
    assert "calibrating" not in second.stderr
    assert files[0].stat().st_mtime_ns == stamp
    # the runs name their network and its calibration, a copy beside the scenario
    pinned = tmp_path / "b" / "scenarios" / "mine.toml"
    assert 'calibration = "mine.calibration.json"' in pinned.read_text()
    copy = pinned.with_name("mine.calibration.json")
    assert copy.read_bytes() == files[0].read_bytes()
    env = load_environment(str(pinned))
    assert env.meta.calibration_file == copy.resolve() and env.meta.road.dynamics.source.startswith("sumo")


def test_a_calibration_does_not_depend_on_the_number_of_workers():
    from av_clpf.experiments.calibration import calibrate
    from av_clpf.worlds.calibrate import CalibrateConfig

    explore = {"periods": 60, "highway_block": 1}  # a few one-episode blocks
    one = calibrate(NET, "highway-env", seed=3, config=CalibrateConfig(**explore, workers=1), progress=False)
    two = calibrate(NET, "highway-env", seed=3, config=CalibrateConfig(**explore, workers=2), progress=False)
    assert one.run["decision_periods"] >= 60 and one.run["episodes"] >= 1
    for name in ("decision_periods", "episodes", "explore", "seed"):
        assert one.run[name] == two.run[name]
    for f in fields(one.counts):
        assert np.array_equal(getattr(one.counts, f.name), getattr(two.counts, f.name)), f.name


def test_every_bundled_network_ships_calibrated_from_both_worlds():
    from av_clpf.road.calibration import WORLDS, bundled_dir, find_calibration
    from av_clpf.scenarios import bundled

    for name in bundled("av"):
        toml = resolve("av", name)
        digest = network_digest(toml.with_name(f"{name}.net.xml.gz"))
        for world in WORLDS:
            found = find_calibration(digest, world)
            assert found is not None and found.parent == bundled_dir(), (name, world)


def test_a_network_generated_twice_has_one_digest(tmp_path):
    """netconvert stamps the time into a comment; the digest (the cache key) is the content."""
    import gzip
    import re

    bundled = resolve("av", "train").with_name("train.net.xml.gz")
    xml = gzip.decompress(bundled.read_bytes())
    stamp = re.compile(rb"generated on [^ ]+")
    assert stamp.search(xml), "the bundled network has netconvert's header"
    again = tmp_path / "again.net.xml"
    again.write_bytes(stamp.sub(b"generated on 2031-01-01T00:00:00", xml, count=1))
    edited = tmp_path / "edited.net.xml"
    edited.write_bytes(xml.replace(b'speed="13.89"', b'speed="13.90"', 1))
    assert network_digest(again) == network_digest(bundled)
    assert network_digest(edited) != network_digest(bundled)
