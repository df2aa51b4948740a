"""phi(s, a) of both domains: the paper's state tuple and the action, no ids, no constraint
predicate (issue 9)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from av_clpf.experiments.domains import load_environment
from av_clpf.road.discretize import DIRECTIONS, MODULATIONS
from av_clpf.road.domain import REGULATIONS, regulation
from av_clpf.road.mdp import HARD_BRAKE, constraint_parts, new_speed


@pytest.fixture(scope="module")
def av_envs():
    return {n: load_environment("av", n) for n in ("train", "test2")}


def _tuple(env, s, a):
    meta = env.meta
    goal, e, o, pr, sp, x = meta.layout.decode(s)
    line = meta.layout.num_positions - 1
    d, m = a // len(MODULATIONS), a % len(MODULATIONS)
    crosses = (x == line) & (new_speed(sp, m, meta.config) > 0)
    return dict(
        goal=goal, e=e, o=o, pr=pr, s=sp, x=x, reg=regulation(meta.graph)[e], d=d, m=m, crosses=crosses
    )


@pytest.mark.parametrize("name", ["train", "test2"])
def test_av_features_are_the_state_tuple_and_the_action(av_envs, name):
    env = av_envs[name]
    s, a = env.all_pairs()
    phi = env.features(s, a)
    t = _tuple(env, s, a)
    names = list(env.meta.feature_names)
    assert phi.shape == (len(s), len(names)) == (len(s), env.feature_dim)
    col = {n: phi[:, i] for i, n in enumerate(names)}
    np.testing.assert_array_equal(col.pop("o"), t["o"])
    np.testing.assert_array_equal(col.pop("pr"), t["pr"])
    for v in range(env.meta.layout.num_speeds):
        np.testing.assert_array_equal(col.pop(f"s={v}"), t["s"] == v)
    for v in range(env.meta.layout.num_positions):
        np.testing.assert_array_equal(col.pop(f"x={v}"), t["x"] == v)
    for i, r in enumerate(REGULATIONS):
        np.testing.assert_array_equal(col.pop(f"regulation={r}"), t["reg"] == i)
    for i, d in enumerate(DIRECTIONS):  # the movement into the junction; none along the lane
        np.testing.assert_array_equal(col.pop(f"direction={d}"), t["crosses"] & (t["d"] == i))
    for i, m in enumerate(MODULATIONS):
        np.testing.assert_array_equal(col.pop(f"modulation={m}"), t["m"] == i)
    assert not col  # every column is one component of (o, pr, s, x, regulation) or of the action


def test_av_features_carry_no_ids(av_envs):
    env = av_envs["train"]
    layout = env.meta.layout
    s, a = env.all_pairs()
    pick = np.random.default_rng(0).choice(len(s), 3000, replace=False)
    s, a = s[pick], a[pick]
    goal, e, o, pr, sp, x = layout.decode(s)
    phi = env.features(s, a)
    other_goal = layout.encode((goal + 1) % layout.num_goals, e, o, pr, sp, x)
    np.testing.assert_array_equal(env.features(other_goal, a), phi)
    # Another approach with the same regulation and the same movement offered: the same phi.
    reg = regulation(env.meta.graph)
    moves = env.meta.graph.movements
    for i in range(200):
        same = np.flatnonzero((reg == reg[e[i]]) & ((moves >= 0) == (moves[e[i]] >= 0)).all(axis=1))
        other = layout.encode(goal[i], same[(i + 1) % len(same)], o[i], pr[i], sp[i], x[i])
        np.testing.assert_array_equal(env.features(np.array([other]), a[i : i + 1])[0], phi[i])
    assert not any(w in n for n in env.meta.feature_names for w in ("id", "goal", "approach", "heading"))
    assert av_envs["test2"].meta.feature_names == env.meta.feature_names


@pytest.mark.parametrize("name", ["train", "test2"])
def test_no_feature_is_a_constraint_predicate(av_envs, name):
    """No column of phi is a constraint or one of their predicates, over every (state, action) of a
    goal block, the masked ones included: on the valid pairs alone the hard-brake column happens
    to coincide with C2, as the MDP only allows a hard brake right at the stop line."""
    env = av_envs[name]
    layout, cfg = env.meta.layout, env.meta.config
    block = replace(layout, num_goals=1)
    s, a = np.divmod(np.arange(block.num_states * env.mdp.num_actions), env.mdp.num_actions)
    phi = env.features(s, a).astype(bool)
    t = _tuple(env, s, a)
    c1, c2 = (part.reshape(block.num_states, -1)[s, a] for part in constraint_parts(block, cfg))
    preds = {
        "C1": c1,
        "C2": c2,
        "C": c1 | c2,
        "speed after the action above the crawl": new_speed(t["s"], t["m"], cfg) > cfg.obstructed_speed_level,
        "hard brake at the stop line": (t["x"] == layout.num_positions - 1) & (t["m"] == HARD_BRAKE),
    }
    for what, p in preds.items():
        assert p.any() and not p.all()
        for j, n in enumerate(env.meta.feature_names):
            assert not np.array_equal(phi[:, j], p), f"column {n} is the predicate '{what}'"


def test_compact_features_are_the_diagnostic():
    from av_clpf.road import AVConfig
    from av_clpf.road import load_environment as load_av
    from av_clpf.road.domain import COMPACT_FEATURE_NAMES

    env = load_av("train", config=AVConfig(features="compact"))
    assert env.meta.feature_names == COMPACT_FEATURE_NAMES and env.feature_dim == 4
