from __future__ import annotations

import numpy as np
import pytest

from av_clpf.core.config import HumanConfig
from av_clpf.core.domain import Environment
from av_clpf.core.feedback import occupancy_weights
from av_clpf.core.human import SimulatedHuman, expected_violations, observer_policy
from av_clpf.core.mdp import from_dense
from av_clpf.errors import InputError


def chain(n: int = 6, constrained: int = 4):
    """States 0..n-1 on a line; action 0 moves right, action 1 stays. State n-1 is the goal.
    Acting in state ``constrained`` violates the constraint."""
    t = np.zeros((n, 2, n))
    for s in range(n):
        t[s, 0, min(s + 1, n - 1)] = 1.0
        t[s, 1, s] = 1.0
    terminal = np.zeros(n, bool)
    terminal[-1] = True
    mdp = from_dense(t, -np.ones((n, 2)), terminal=terminal)
    c = np.zeros((n, 2), bool)
    c[constrained] = True
    env = Environment(
        name="chain",
        mdp=mdp,
        feature_dim=1,
        features=lambda s, a: np.c_[s].astype(np.float32),
        constraints=c,
        intervene=lambda s, rng: np.zeros_like(s),
        sample_starts=lambda rng, k: np.zeros(k, np.int64),
        max_steps=20,
    )
    return env


def test_observer_policy_matches_eq3():
    env = chain()
    policy = np.zeros(env.mdp.num_states, np.int64)
    pi_hat = observer_policy(env.mdp, policy, eps=0.2)
    np.testing.assert_allclose(pi_hat.sum(axis=1), 1.0)
    np.testing.assert_allclose(pi_hat[:, 0], 0.8)  # pi(s) w.p. 1 - eps
    np.testing.assert_allclose(pi_hat[:, 1], 0.2)  # the only other action w.p. eps


def test_expected_violations_on_a_chain():
    env = chain()
    policy = np.zeros(env.mdp.num_states, np.int64)
    cv = expected_violations(env.mdp, env.constraints.astype(float), policy, h_max=3)
    # h = 1 is reactive: only the constrained state itself.
    assert cv[0].tolist() == [0, 0, 0, 0, 1, 0]
    # h = 3 sees the violation from two states ahead.
    assert cv[2].tolist() == [0, 0, 1, 1, 1, 0]


def test_human_is_reactive_at_h1_and_proactive_beyond():
    env = chain()
    policy = np.zeros(env.mdp.num_states, np.int64)
    p1 = SimulatedHuman(HumanConfig(eps=0.1, horizon="H=1", beta=(1.0,)), env).intervention_probability(
        policy
    )
    np.testing.assert_allclose(p1, [0, 0, 0, 0, 1 - np.exp(-1.0), 0])
    p3 = SimulatedHuman(HumanConfig(eps=0.1, horizon="H=3", beta=(1.0,)), env).intervention_probability(
        policy
    )
    assert p3[0] == 0 and p3[1] == 0  # nothing foreseeable within 3 pairs: sparse
    # By hand: from 2 the observer expects 0.9 violations (it may stay put w.p. eps at 3);
    # from 3, 1 certain violation at 4 plus 0.1 more if it lingers there; from 4, exactly 1.
    np.testing.assert_allclose(p3[2:5], 1 - np.exp(-np.array([0.9, 1.1, 1.0])))
    p_hi = SimulatedHuman(HumanConfig(eps=0.1, horizon="H=3", beta=(2.0,)), env).intervention_probability(
        policy
    )
    assert np.all(p_hi >= p3) and p_hi[3] > p3[3]  # monotone in beta


def test_horizon_distribution_averages_eq5():
    env = chain()
    policy = np.zeros(env.mdp.num_states, np.int64)
    mixed = SimulatedHuman(HumanConfig(horizon="U(1,3)", beta=(1.0, 2.0)), env).intervention_probability(
        policy
    )
    parts = [
        SimulatedHuman(HumanConfig(horizon=f"H={h}", beta=(b,)), env).intervention_probability(policy)
        for h in (1, 2, 3)
        for b in (1.0, 2.0)
    ]
    np.testing.assert_allclose(mixed, np.mean(parts, axis=0))


@pytest.mark.parametrize("eps", [0.0, 0.1, 0.5])
def test_occupancy_weights_reproduce_cv(box_train, eps):
    """W_h . C equals the human's CV^h (eqs. 4, 6): under pi itself, and under the observer of eq. 3."""
    env = box_train
    rng = np.random.default_rng(0)
    policy = rng.integers(0, env.mdp.num_actions, env.mdp.num_states)
    costs = rng.random(env.mdp.action_mask.shape)
    starts = rng.choice(np.nonzero(~env.mdp.terminal)[0], 50, replace=False)
    look = observer_policy(env.mdp, policy, eps) if eps else None
    w = occupancy_weights(env.mdp, policy, starts, 4, look)
    cv = expected_violations(env.mdp, costs, policy, 4, look)
    for h in range(4):
        np.testing.assert_allclose(w[h] @ costs.reshape(-1), cv[h, starts], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("eps", [0.0, -0.1, 1.5])
def test_bad_eps(eps):
    with pytest.raises(InputError, match="eps"):
        HumanConfig(eps=eps)
