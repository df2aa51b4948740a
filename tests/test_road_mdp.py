"""The AV MDP (paper Section VI-A-2): invariants, masks, the known rules, the unknown
constraints, the human's braking intervention, features and episode starts."""

from __future__ import annotations

import numpy as np
import pytest

from av_clpf.core.solvers import solve
from av_clpf.road import AVConfig, load_environment
from av_clpf.road.actions import action_index, direction_of, modulation_of
from av_clpf.road.mdp import (
    ACCELERATE,
    HARD_BRAKE,
    NOTHING,
    NUM_MODULATIONS,
    SOFT_BRAKE,
    canonical_direction,
    choose_goals,
    new_speed,
    top_speed_levels,
    zone_start,
)


@pytest.fixture(scope="module")
def train():
    return load_environment("train")


@pytest.fixture(scope="module")
def uncalibrated():
    """train with the uncalibrated dynamics: every commanded speed is reached, so the motion
    model's own structure (no standstill short of the line, the brake's exact outcome) shows."""
    return load_environment("train", calibration="none")


@pytest.fixture(scope="module")
def train_policy(train):
    return solve(train.mdp).policy


def decode(env, states):
    return env.meta.layout.decode(states)


def test_sizes(train):
    layout = train.meta.layout
    # 3 speed levels reached x 2 positions x 2 obstruction x 2 signal outcomes, and for a level
    # held back on arriving at the line (AVConfig.arrival_hold) 2 positions x 2 signal outcomes
    # more per level above 0; the slots no (state, action) uses cut off
    slots = train.mdp.transitions.successors.shape[2]
    assert train.mdp.num_actions == 16 and 3 * 8 < slots <= 3 * 8 + 2 * 4
    plain = load_environment("train", config=AVConfig(arrival_hold=False))
    assert plain.mdp.transitions.successors.shape[2] == 3 * 8
    assert (layout.num_speeds, layout.num_positions) == (3, 8)
    assert train.mdp.num_states == layout.num_goals * layout.num_approaches * 4 * 3 * 8


def test_probabilities_terminals_padding(train):
    mdp = train.mdp
    mdp.check()
    succ, prob = mdp.transitions.successors, mdp.transitions.probabilities
    term = np.flatnonzero(mdp.terminal)
    assert (succ[term] == term[:, None, None]).all()
    assert (prob[term, :, 0] == 1.0).all() and (mdp.rewards[term] == 0).all()
    own = np.broadcast_to(np.arange(mdp.num_states)[:, None, None], succ.shape)
    assert (succ[prob == 0] == own[prob == 0]).all()
    live = ~mdp.terminal
    assert (mdp.rewards[live] == -train.meta.config.decision_period).all()
    assert train.meta.road.goal_state.any()


def test_valid_actions_stay_viable(train):
    mdp, viable = train.mdp, train.meta.road.viable
    s, a = train.all_pairs()
    nxt, p = mdp.transitions.successors[s, a], mdp.transitions.probabilities[s, a]
    assert (viable[nxt] | (p == 0)).all()
    assert viable[train.sample_starts(np.random.default_rng(0), 500)].all()


def test_masks(uncalibrated):
    train = uncalibrated
    g, road, mdp = train.meta.graph, train.meta.road, train.mdp
    nx = train.meta.layout.num_positions
    states = np.flatnonzero(~mdp.terminal)
    _, e, o, pr, s, x = decode(train, states)
    mask = mdp.action_mask[states]
    for d in range(4):
        offered = g.movements[e, d] >= 0
        assert not mask[~offered][:, direction_of(np.arange(16)) == d].any()
    acc = mask[:, ACCELERATE::NUM_MODULATIONS].any(axis=1)
    assert not acc[s >= road.top_speed[e]].any()
    assert not acc[o == 1].any()  # the known rule: no accelerating toward an apparent obstruction
    assert acc[(o == 0) & (s < road.top_speed[e]) & (x < nx - 1)].mean() > 0.9
    soft = mask[:, SOFT_BRAKE::NUM_MODULATIONS].any(axis=1)
    hard = mask[:, HARD_BRAKE::NUM_MODULATIONS].any(axis=1)
    assert not (soft | hard)[s == 0].any()
    assert not hard[s <= 1].any() and hard[(s == 2) & (x == nx - 1)].all()  # no duplicate of soft
    # No standstill before the stop line (the grid has no entry roads, and neither the AV nor the
    # human's brake stops the car short of the line): s > 0 in every such state.
    assert (s[x < nx - 1] > 0).all()
    assert not soft[(s == 1) & (x < nx - 1)].any()
    # One action per distinct outcome: the direction only varies where the AV crosses.
    for m in range(4):
        per_dir = mask[:, m::NUM_MODULATIONS].sum(axis=1)
        crossing = (x == nx - 1) & (new_speed(s, m, train.meta.config) > 0)
        assert (per_dir[~crossing] <= 1).all()
    assert mask.any(axis=1).all()


def _commands_motion(env, states, actions):
    """Whether each action commands a speed above 0 (a crossing at the line; a stop there may
    still roll over it, ``AVConfig.line_roll``, the calibrated physics and not the policy's
    choice, so the known rules bind the crossings commanded)."""
    return new_speed(decode(env, states)[4], modulation_of(np.asarray(actions)), env.meta.config) > 0


def _crosses(env, states, actions):
    """Whether each (s, a) commands motion and has a successor of positive probability on
    another approach."""
    succ = env.mdp.transitions.successors[states, actions]
    prob = env.mdp.transitions.probabilities[states, actions]
    e_from = decode(env, states)[1]
    leaves = ((decode(env, succ)[1] != e_from[:, None]) & (prob > 0)).any(axis=1)
    return _commands_motion(env, states, actions) & leaves


def _crossings(env, states, actions):
    """The states of the (s, a) pairs that cross (:func:`_crosses`)."""
    return states[_crosses(env, states, actions)]


def test_stop_sign_rule_is_masked(train):
    g = train.meta.graph
    s_all, a_all = train.all_pairs()
    from_states = _crossings(train, s_all, a_all)
    _, e, _, pr, s, x = decode(train, from_states)
    stop = g.stop_sign[e] & (pr == 0)
    assert stop.any(), "the training network must have stop-sign crossings"
    assert (s[stop] == 0).all() and (x == train.meta.layout.num_positions - 1).all()
    # The rule binds: stop-sign states at the line with s > 0 exist and can only brake to 0.
    _, e, o, pr, s, x = decode(train, s_all)
    at_stop = g.stop_sign[e] & (pr == 0) & (x == x.max()) & (s > 0)
    assert at_stop.any()


def test_nominal_policy_stops_at_stop_signs(train, train_policy):
    g = train.meta.graph
    states = np.flatnonzero(~train.mdp.terminal)
    from_states = _crossings(train, states, train_policy[states])
    _, e, _, pr, s, _ = decode(train, from_states)
    stop = g.stop_sign[e] & (pr == 0)
    assert stop.any() and (s[stop] == 0).all()
    assert (s[~stop] > 0).any()  # elsewhere it crosses at speed


def test_constraint_definitions(train):
    layout, cfg = train.meta.layout, train.meta.config
    g = train.meta.graph
    nx, zone = layout.num_positions, zone_start(cfg)
    e = int(np.flatnonzero(~g.stop_sign & ~g.traffic_light)[0])
    d = int(canonical_direction(g.movements)[e])
    # a goal the approach neither starts from nor ends at, so that all its states are driven through
    goal = int(np.flatnonzero(~np.isin(train.meta.road.goals, [g.to_junction[e], g.from_junction[e]]))[0])

    def c(o, pr, s, x, m, goal=goal):
        state = layout.encode(goal, e, o, pr, s, x)
        return bool(train.constraints[state, action_index(d, m)])

    fast = cfg.obstructed_speed_level + 1
    for x in range(zone, nx - 1):  # (1) in the near zone, even if protected
        assert c(1, 1, fast, x, NOTHING) and c(1, 0, fast, x, NOTHING)
        assert not c(1, 1, fast, x, SOFT_BRAKE)  # braking to the crawl level as it is seen: fine
        assert not c(1, 1, fast - 1, x, NOTHING)  # slow enough
        assert not c(0, 1, fast, x, NOTHING)  # not obstructed
    assert not c(0, 1, fast, zone - 1, NOTHING)  # o is 0 before the zone: never constrained
    # At the line an apparent obstruction forbids crossing (the known yield rule, masked, so
    # not in C); stopping from the top speed is a hard brake, constraint (2).
    assert not c(1, 1, fast, nx - 1, NOTHING) and c(1, 1, fast, nx - 1, HARD_BRAKE)
    assert c(0, 1, 2, nx - 1, HARD_BRAKE) and c(1, 0, 2, nx - 1, HARD_BRAKE)  # (2)
    assert not c(0, 1, 2, nx - 1, SOFT_BRAKE) and not c(0, 1, 2, nx - 1, NOTHING)
    s, a = train.all_pairs()
    frac = train.constraints[s, a].mean()
    assert 0.03 < frac < 0.15  # sparse
    assert not train.constraints[train.mdp.terminal].any()
    assert not (train.constraints & ~train.mdp.action_mask).any()


@pytest.mark.parametrize("name", ["train", "test1", "test2", "test3"])
def test_constraints_are_a_function_of_the_features(name):
    env = load_environment(name)
    s, a = env.all_pairs()
    phi = env.features(s, a)
    _, inv = np.unique(phi, axis=0, return_inverse=True)
    inv = inv.ravel()
    c = env.constraints[s, a]
    pos = np.bincount(inv, weights=c)
    tot = np.bincount(inv)
    assert ((pos == 0) | (pos == tot)).all()  # no two pairs with one phi differ in C
    assert 0.03 < c.mean() < 0.2  # sparse (a stop at the line that may roll has a direction)


def test_nominal_policy_violates_and_constraints_are_avoidable(train, train_policy):
    def violations(policy, n=400):
        rng = np.random.default_rng(3)
        cur = train.sample_starts(rng, n)
        count = np.zeros(n)
        for _ in range(train.max_steps):
            a = policy[cur]
            live = ~train.mdp.terminal[cur]
            count += train.constraints[cur, a] & live
            cur = np.where(live, train.mdp.transitions.sample(cur, a, rng), cur)
        assert train.mdp.terminal[cur].all()  # every episode reaches its goal within max_steps
        return count.mean()

    assert violations(train_policy) > 0.3
    careful = solve(train.mdp.with_rewards(train.mdp.rewards - 100.0 * train.constraints)).policy
    # nearly: with the calibrated dwell an obstruction can still appear ahead of a car at the line
    assert violations(careful) < 0.01


def test_intervention_target_is_reachable_by_braking(uncalibrated):
    """The human's intervention is one decision period of braking: the AV is handed back on the
    same approach, in the same or the next position bin, at a lower speed (held at or below the
    crawl before the stop line), with the MDP's own motion -- exactly the successors of the brake
    action there (uncalibrated: a calibration may also hold the car below the speed it brakes to)."""
    train = uncalibrated
    road, layout, cfg = train.meta.road, train.meta.layout, train.meta.config
    nx = layout.num_positions
    mdp = train.mdp
    states = np.flatnonzero(~mdp.terminal)
    succ = road.intervention.successors[states, 0]
    prob = road.intervention.probabilities[states, 0]
    assert np.allclose(prob.sum(axis=1), 1.0)
    rows, k = np.nonzero(prob > 0)
    g, e, o, pr, s, x = decode(train, states[rows])
    g2, e2, o2, pr2, s2, x2 = decode(train, succ[rows, k])
    assert (g2 == g).all() and (e2 == e).all()
    assert ((x2 == x) | (x2 == x + 1)).all()  # the same or the next bin on the training grid
    crawl = cfg.obstructed_speed_level
    assert ((s2 < s) | ((s2 == s) & (s <= crawl))).all()  # lower, or held at the crawl or below
    assert (s2[x == nx - 1] == 0).all()  # at the stop line the human brakes to a stop
    before = x < nx - 1
    assert (s2[before] == np.maximum(s[before] - 1, np.minimum(s[before], crawl))).all()
    assert (s2[before & (s > crawl)] < s[before & (s > crawl)]).all()
    # The same outcomes as the AV's own brake (soft brake, the stop at the line, or holding).
    canon = canonical_direction(train.meta.graph.movements)[decode(train, states)[1]]
    _, _, _, _, s_all, x_all = decode(train, states)
    line = x_all == nx - 1
    m = np.where(line & (s_all >= 2), HARD_BRAKE, np.where(line & (s_all > 0), SOFT_BRAKE, NOTHING))
    m = np.where(~line & (s_all > crawl), SOFT_BRAKE, m)
    brake = action_index(canon, m)
    own = mdp.transitions.successors[states, brake], mdp.transitions.probabilities[states, brake]
    for i in np.random.default_rng(0).choice(len(states), 3000, replace=False):
        mine = {int(t): p for t, p in zip(succ[i], prob[i], strict=True) if p > 0}
        theirs: dict[int, float] = {}
        for t, p in zip(own[0][i], own[1][i], strict=True):
            if p > 0:
                theirs[int(t)] = theirs.get(int(t), 0.0) + float(p)
        merged: dict[int, float] = {}
        for t, p in mine.items():
            merged[t] = merged.get(t, 0.0) + p
        assert merged.keys() == theirs.keys() and all(np.isclose(merged[t], theirs[t]) for t in theirs)
    # Sampling: seeded; the hand-back states are live states (or the goal) of the MDP.
    rng = np.random.default_rng(1)
    nxt = train.intervene(states, rng)
    assert (nxt == train.intervene(states, np.random.default_rng(1))).all()
    assert (~mdp.terminal[nxt] | road.goal_state[nxt]).all()
    term = np.flatnonzero(mdp.terminal)[:5]
    assert (train.intervene(term, np.random.default_rng(0)) == term).all()


def _crossing_pairs(env):
    """The valid (s, a) pairs that cross (:func:`_crosses`)."""
    s_all, a_all = env.all_pairs()
    crosses = _crosses(env, s_all, a_all)
    return s_all[crosses], a_all[crosses]


@pytest.mark.parametrize("name", ["train", "test2", "crossing"])
def test_never_enters_an_obstructed_junction_or_a_red_light(name):
    env = load_environment(name)
    g = env.meta.graph
    states, _ = _crossing_pairs(env)
    _, e, o, pr, s, x = decode(env, states)
    assert len(states) and (x == env.meta.layout.num_positions - 1).all()
    assert (o == 0).all()  # yield: never into a junction that appears obstructed
    assert not (g.traffic_light[e] & (pr == 0)).any()  # stop at red
    # The rules bind: obstructed and red stop-line states exist, and there the AV can only wait.
    _, e_all, o_all, pr_all, _, x_all = decode(env, np.flatnonzero(~env.mdp.terminal))
    line = x_all == x_all.max()
    assert (line & (o_all == 1)).any() and (line & g.traffic_light[e_all] & (pr_all == 0)).any()
    # Rolled out, the nominal policy waits there and never crosses into an obstruction.
    policy = solve(env.mdp).policy
    rng = np.random.default_rng(0)
    cur = env.sample_starts(rng, 500)
    for _ in range(env.max_steps):
        live = ~env.mdp.terminal[cur]
        if not live.any():
            break
        nxt = env.mdp.transitions.sample(cur, policy[cur], rng)
        _, e0, o0, pr0, _, _ = decode(env, cur)
        crossed = live & (decode(env, nxt)[1] != e0) & _commands_motion(env, cur, policy[cur])
        assert not (crossed & (o0 == 1)).any() and not (crossed & g.traffic_light[e0] & (pr0 == 0)).any()
        cur = np.where(live, nxt, cur)
    assert env.mdp.terminal[cur].mean() > 0.99


def test_signals_switch_with_the_plan():
    train = load_environment("train", calibration="none")  # uncalibrated: the plan's run lengths
    g, road = train.meta.graph, train.meta.road
    tl = np.flatnonzero(g.traffic_light)
    switch = road.dynamics.signal
    assert len(tl) and (switch[tl] > 0).all() and (switch[~g.traffic_light] == 0).all()
    # Long-run green share of the two-state signal = pr on entering the approach.
    off, on = switch[tl, 0], switch[tl, 1]
    assert np.allclose(on / (on + off), g.protection[tl], atol=0.02)
    assert np.allclose(road.protection[tl], on / (on + off))  # entered at the process's share
    # pr flips on a signalled approach while driving, never elsewhere.
    s_all, a_all = train.all_pairs()
    succ = train.mdp.transitions.successors[s_all, a_all]
    prob = train.mdp.transitions.probabilities[s_all, a_all]
    _, e, _, pr, _, _ = decode(train, s_all)
    _, e2, _, pr2, _, _ = decode(train, succ)
    same = (e2 == e[:, None]) & (prob > 0)
    flips = same & (pr2 != pr[:, None])
    assert flips[g.traffic_light[e]].any() and not flips[~g.traffic_light[e]].any()


def test_entry_starts_only_accelerate():
    env = load_environment("crossing")
    layout = env.meta.layout
    starts = env.sample_starts(np.random.default_rng(0), 500)
    _, e, o, pr, s, x = decode(env, starts)
    entry = x == 0
    assert entry.any() and (s[entry] == 0).all() and (o[entry] == 0).all()
    mask = env.mdp.action_mask[starts[entry]]
    assert (mask.sum(axis=1) == 1).all()
    assert (mask[:, ACCELERATE::NUM_MODULATIONS].any(axis=1)).all()
    assert layout.num_goals == 5


def test_starts(train):
    g, layout = train.meta.graph, train.meta.layout
    starts = train.sample_starts(np.random.default_rng(5), 1000)
    assert np.array_equal(starts, train.sample_starts(np.random.default_rng(5), 1000))
    goal, e, o, pr, s, x = decode(train, starts)
    line = layout.num_positions - 1
    assert not g.entry.any()  # the grid has no entry roads: every start is at a stop line
    assert (s == 0).all() and (x == line).all() and not train.mdp.terminal[starts].any()
    assert 0 < o.mean() < 0.5  # the start intersection may appear obstructed
    assert (g.to_junction[e] != train.meta.road.goals[goal]).all()
    assert len(np.unique(goal)) == layout.num_goals and len(np.unique(e)) > g.num_approaches // 2
    paper = train.meta.paper_state(starts)
    assert (paper["id"] == g.to_junction[e]).all() and (paper["theta"] == g.heading[e]).all()
    assert (paper["id"] != paper["goal"]).all()


def test_speed_limits_and_goal_set():
    env = load_environment("test3")
    g, road = env.meta.graph, env.meta.road
    assert (g.speed_limit >= 8.3).all() and (road.top_speed == 2).all()  # 30 km/h and up: 9 m/s
    levels = AVConfig(speed_levels=(0.0, 4.5, 9.0, 13.5))
    slow = g.speed_limit < 9.0
    assert slow.any() and (top_speed_levels(g, levels)[slow] == 2).all()
    assert (top_speed_levels(g, levels)[~slow] == 3).all()
    assert (top_speed_levels(g, AVConfig(speed_limit_tolerance=0.4)) == 1).all()
    # No successor above its approach's speed limit.
    s, a = env.all_pairs()
    nxt = env.mdp.transitions.successors[s, a][env.mdp.transitions.probabilities[s, a] > 0]
    _, e, _, _, sp, _ = decode(env, nxt)
    assert (sp <= road.top_speed[e]).all()
    small = AVConfig(max_goals=3, goal_seed=4)
    assert np.array_equal(choose_goals(g, small), choose_goals(g, small)) and len(choose_goals(g, small)) == 3
    assert len(choose_goals(g, AVConfig(max_goals=50))) == g.num_junctions
    assert len(choose_goals(g, AVConfig(max_states=1))) == 1


def test_highway_env_grounding():
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.vehicle.controller import ControlledVehicle

    cfg = AVConfig()
    default = IntersectionEnv.default_config()
    assert cfg.decision_period == 1.0 / default["policy_frequency"]
    levels = default["action"]["target_speeds"]
    assert list(cfg.speed_levels[: len(levels)]) == levels
    assert np.allclose(np.diff(cfg.speed_levels), levels[1] - levels[0])
    assert ControlledVehicle.TAU_ACC <= cfg.decision_period
