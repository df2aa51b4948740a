"""The AV MDP (paper Section VI-A-2): invariants, masks, the stop-sign rule, the unknown
constraints, the human's braking intervention, features and episode starts."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("sumolib")

from av_clpf.core.solvers import solve  # noqa: E402
from av_clpf.road import AVConfig, load_environment  # noqa: E402
from av_clpf.road.mdp import (  # noqa: E402
    ACCELERATE,
    HARD_BRAKE,
    NOTHING,
    NUM_MODULATIONS,
    SOFT_BRAKE,
    choose_goals,
    top_speed_levels,
)


@pytest.fixture(scope="module")
def train():
    return load_environment("train")


@pytest.fixture(scope="module")
def train_policy(train):
    return solve(train.mdp).policy


def decode(env, states):
    return env.info["layout"].decode(states)


def test_sizes(train):
    layout = train.info["layout"]
    assert train.mdp.num_actions == 16 and train.mdp.transitions.successors.shape[2] == 4
    assert train.mdp.num_states == layout.num_goals * layout.num_approaches * 4 * 4 * 4
    assert train.feature_dim == 17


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
    assert (mdp.rewards[live] == -train.info["config"].decision_period).all()
    assert train.info["road"].goal_state.any()


def test_valid_actions_stay_viable(train):
    mdp, viable = train.mdp, train.info["road"].viable
    s, a = train.all_pairs()
    nxt, p = mdp.transitions.successors[s, a], mdp.transitions.probabilities[s, a]
    assert (viable[nxt] | (p == 0)).all()
    assert viable[train.sample_starts(np.random.default_rng(0), 500)].all()


def test_masks(train):
    g, road, mdp = train.info["graph"], train.info["road"], train.mdp
    states = np.flatnonzero(~mdp.terminal)
    _, e, o, pr, s, x = decode(train, states)
    mask = mdp.action_mask[states]
    for d in range(4):
        offered = g.movements[e, d] >= 0
        assert not mask[~offered][:, d * 4 : d * 4 + 4].any()
    acc = mask[:, ACCELERATE::NUM_MODULATIONS].any(axis=1)
    assert not acc[s >= road.top_speed[e]].any()
    brake = mask[:, SOFT_BRAKE::NUM_MODULATIONS].any(axis=1) | mask[:, HARD_BRAKE::NUM_MODULATIONS].any(
        axis=1
    )
    assert not brake[s == 0].any()
    assert mask.any(axis=1).all()


def _crossings(env, states, actions):
    """(state, successor) pairs of positive probability that change approach."""
    succ = env.mdp.transitions.successors[states, actions]
    prob = env.mdp.transitions.probabilities[states, actions]
    rows, k = np.nonzero(prob > 0)
    e_from = decode(env, states[rows])[1]
    e_to = decode(env, succ[rows, k])[1]
    crossing = e_from != e_to
    return states[rows][crossing]


def test_stop_sign_rule_is_masked(train):
    g = train.info["graph"]
    s_all, a_all = train.all_pairs()
    from_states = _crossings(train, s_all, a_all)
    _, e, _, pr, s, x = decode(train, from_states)
    stop = g.stop_sign[e] & (pr == 0)
    assert stop.any(), "the training network must have stop-sign crossings"
    assert (s[stop] == 0).all() and (x == train.info["layout"].num_positions - 1).all()
    # The rule binds: stop-sign states at the line with s > 0 exist and can only brake to 0.
    _, e, o, pr, s, x = decode(train, s_all)
    at_stop = g.stop_sign[e] & (pr == 0) & (x == x.max()) & (s > 0)
    assert at_stop.any()


def test_nominal_policy_stops_at_stop_signs(train, train_policy):
    g = train.info["graph"]
    states = np.flatnonzero(~train.mdp.terminal)
    from_states = _crossings(train, states, train_policy[states])
    _, e, _, pr, s, _ = decode(train, from_states)
    stop = g.stop_sign[e] & (pr == 0)
    assert stop.any() and (s[stop] == 0).all()
    assert (s[~stop] > 0).any()  # elsewhere it crosses at speed


def test_constraint_definitions(train):
    layout, cfg = train.info["layout"], train.info["config"]
    g = train.info["graph"]
    nx = layout.num_positions
    e = int(np.flatnonzero(~g.stop_sign & (train.info["road"].top_speed == 3))[0])
    d = int(np.flatnonzero(g.movements[e] >= 0)[0])

    def c(o, pr, s, x, m, goal=0):
        state = layout.encode(goal, e, o, pr, s, x)
        return bool(train.constraints[state, d * 4 + m])

    fast = cfg.obstructed_speed_level + 1
    assert c(1, 1, fast, nx - 2, NOTHING) and c(1, 0, fast, nx - 1, NOTHING)  # (1), even if protected
    assert c(1, 1, fast - 1, nx - 2, ACCELERATE)
    assert not c(0, 1, fast, nx - 2, NOTHING)  # not obstructed
    assert not c(1, 1, fast, 0, NOTHING)  # far away
    assert not c(1, 1, fast, nx - 2, SOFT_BRAKE)  # braking
    assert not c(1, 1, fast - 1, nx - 2, NOTHING)  # slow enough
    assert c(0, 1, 2, nx - 1, HARD_BRAKE) and not c(0, 1, 2, nx - 2, HARD_BRAKE)  # (2)
    s, a = train.all_pairs()
    frac = train.constraints[s, a].mean()
    assert 0.02 < frac < 0.3
    assert not train.constraints[train.mdp.terminal].any()
    assert not (train.constraints & ~train.mdp.action_mask).any()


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
    assert violations(careful) == 0.0


def test_human_brakes(train):
    road, layout = train.info["road"], train.info["layout"]
    states = np.flatnonzero(~train.mdp.terminal)
    act = road.brake_action[states]
    _, e, o, pr, s, x = decode(train, states)
    m = act % NUM_MODULATIONS
    assert np.isin(m[s > 0], [SOFT_BRAKE, HARD_BRAKE]).all()
    assert (m[s == 0] == NOTHING).all()
    assert train.mdp.action_mask[states, act].all()
    # Soft brake is preferred; a hard brake only where the soft one is impossible.
    assert (m[s > 0] == SOFT_BRAKE).mean() > 0.9
    assert not train.constraints[states, act][(s > 0) & (x < layout.num_positions - 1)].any()
    fast = states[(s == 3) & (x == 1)]
    nxt = train.intervene(fast, np.random.default_rng(1))
    again = train.intervene(fast, np.random.default_rng(1))
    assert (nxt == again).all()
    _, e2, _, _, s2, x2 = decode(train, nxt)
    assert (s2 == 2).all() and (e2 == decode(train, fast)[1]).all() and (x2 >= 1).all()
    term = np.flatnonzero(train.mdp.terminal)[:5]
    assert (train.intervene(term, np.random.default_rng(0)) == term).all()


def test_features_have_no_map_or_goal_identity(train):
    layout = train.info["layout"]
    rng = np.random.default_rng(0)
    s, a = train.all_pairs()
    pick = rng.choice(len(s), 2000, replace=False)
    phi = train.features(s[pick], a[pick])
    assert phi.dtype == np.float32 and phi.shape == (2000, train.feature_dim)
    assert (phi >= 0).all() and (phi <= 1).all()
    _, e, o, pr, sp, x = decode(train, s[pick])
    other_goal = layout.encode((decode(train, s[pick])[0] + 1) % layout.num_goals, e, o, pr, sp, x)
    assert np.array_equal(train.features(other_goal, a[pick]), phi)
    assert np.array_equal(phi[:, 9:13].sum(axis=1), np.ones(2000, np.float32))
    assert np.array_equal(phi[:, 13:17].sum(axis=1), np.ones(2000, np.float32))
    test3 = load_environment("test3")
    assert test3.feature_dim == train.feature_dim
    assert test3.info["feature_names"] == train.info["feature_names"]


def test_starts(train):
    g, layout = train.info["graph"], train.info["layout"]
    starts = train.sample_starts(np.random.default_rng(5), 1000)
    assert np.array_equal(starts, train.sample_starts(np.random.default_rng(5), 1000))
    goal, e, o, pr, s, x = decode(train, starts)
    assert (s == 0).all() and (x == 0).all() and not train.mdp.terminal[starts].any()
    assert (g.to_junction[e] != train.info["road"].goals[goal]).all()
    assert len(np.unique(goal)) == layout.num_goals and len(np.unique(e)) > g.num_approaches // 2
    paper = train.info["paper_state"](starts)
    assert (paper["id"] == g.to_junction[e]).all() and (paper["theta"] == g.heading[e]).all()
    assert (paper["id"] != paper["goal"]).all()


def test_speed_limits_and_goal_set():
    env = load_environment("test3")
    g, road = env.info["graph"], env.info["road"]
    slow = g.speed_limit < 9.0
    assert slow.any() and (road.top_speed[slow] == 2).all() and (road.top_speed[~slow] == 3).all()
    assert (top_speed_levels(g, AVConfig(speed_limit_tolerance=1.0))[slow] == 1).all()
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
    highway_env = pytest.importorskip("highway_env")
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.vehicle.controller import ControlledVehicle

    del highway_env
    cfg = AVConfig()
    default = IntersectionEnv.default_config()
    assert cfg.decision_period == 1.0 / default["policy_frequency"]
    levels = default["action"]["target_speeds"]
    assert list(cfg.speed_levels[: len(levels)]) == levels
    assert np.allclose(np.diff(cfg.speed_levels), levels[1] - levels[0])
    assert ControlledVehicle.TAU_ACC <= cfg.decision_period
