"""Goal-reaching (SSP) solvers: almost-sure reachability, proper policy iteration, the lexicographic
SSP and its slack semantics, against enumeration of every deterministic policy of small MDPs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from av_clpf.core import solvers
from av_clpf.core.mdp import TabularMDP, Transitions, from_dense, random_sparse_mdp
from av_clpf.core.solvers import (
    goal_reach,
    lexicographic,
    lexicographic_ssp,
    ssp_policy_evaluation,
    ssp_policy_iteration,
)

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)


@st.composite
def goal_mdps(draw: st.DrawFn) -> TabularMDP:
    """A small MDP with goals, masks, sparse successors (so traps and zero-cost loops are common)
    and rewards <= 0 that are often 0."""
    n = draw(st.integers(2, 6))
    a = draw(st.integers(1, 3))
    k = draw(st.integers(1, 2))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    base = random_sparse_mdp(n, a, k, rng, discount=0.9)
    mask = rng.random((n, a)) < 0.8
    mask[np.arange(n), rng.integers(0, a, n)] = True
    terminal = rng.random(n) < 0.3
    terminal[rng.integers(0, n)] = True
    rewards = -rng.integers(0, 3, size=(n, a)).astype(float)
    return TabularMDP(base.transitions, rewards, terminal, mask, 0.9)


def _policies(mdp: TabularMDP):
    """Every deterministic policy over the valid actions (terminal states: their first one)."""
    valid = [np.flatnonzero(row).tolist() for row in mdp.action_mask]
    choices = [v[:1] if mdp.terminal[s] else v for s, v in enumerate(valid)]
    for pol in itertools.product(*choices):
        yield np.array(pol, dtype=np.int64)


def _proper_from(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """States from which the policy's chain is absorbed in a terminal state with probability 1:
    every state it can reach can itself reach a terminal state."""
    n = mdp.num_states
    adj = np.zeros((n, n), bool)
    for s in range(n):
        if not mdp.terminal[s]:
            p = mdp.transitions.probabilities[s, policy[s]]
            adj[s, mdp.transitions.successors[s, policy[s]][p > 0]] = True
    reach = np.eye(n, dtype=bool) | adj
    for _ in range(n):
        reach = reach | (reach.astype(int) @ reach.astype(int) > 0)
    to_goal = reach[:, mdp.terminal].any(axis=1)
    return np.array([to_goal[reach[s]].all() for s in range(n)])


def _value(mdp: TabularMDP, policy: np.ndarray, rewards: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Undiscounted V^pi on ``states`` (closed under pi, proper there), NaN elsewhere."""
    n = mdp.num_states
    idx = np.flatnonzero(states & ~mdp.terminal)
    v = np.full(n, np.nan)
    v[states] = 0.0
    if idx.size:
        p = np.zeros((n, n))
        t = mdp.transitions
        for s in idx:
            np.add.at(p[s], t.successors[s, policy[s]], t.probabilities[s, policy[s]])
        a = np.eye(idx.size) - p[np.ix_(idx, idx)]
        v[idx] = np.linalg.solve(a, rewards[idx, policy[idx]])
    return v


def _enumerate(mdp: TabularMDP, rewards: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(W, the best V over proper policies, -inf outside W) by enumeration."""
    best = np.full(mdp.num_states, -np.inf)
    reach = np.zeros(mdp.num_states, bool)
    for pol in _policies(mdp):
        ok = _proper_from(mdp, pol)
        reach |= ok
        best = np.where(ok, np.maximum(best, np.nan_to_num(_value(mdp, pol, rewards, ok), nan=-np.inf)), best)
    return reach, best


@SETTINGS
@given(goal_mdps())
def test_goal_reach_is_where_some_policy_is_proper(mdp: TabularMDP) -> None:
    wr = goal_reach(mdp)
    reach, _ = _enumerate(mdp, mdp.rewards)
    np.testing.assert_array_equal(wr.reach, reach)
    # The returned policy is proper on W and uses A_W, whose successors stay in W.
    assert _proper_from(mdp, wr.policy)[wr.reach].all()
    live = wr.reach & ~mdp.terminal
    assert wr.action_mask[live, wr.policy[live]].all()
    succ_in_w = (wr.reach[mdp.transitions.successors] | (mdp.transitions.probabilities <= 0)).all(axis=2)
    assert (succ_in_w | ~wr.action_mask)[live].all()
    assert not wr.action_mask[~wr.reach].any()


@SETTINGS
@given(goal_mdps())
def test_ssp_policy_iteration_is_the_best_proper_policy(mdp: TabularMDP) -> None:
    sol = ssp_policy_iteration(mdp)
    reach, best = _enumerate(mdp, mdp.rewards)
    np.testing.assert_allclose(sol.values[reach], best[reach], atol=1e-9)
    assert np.isneginf(sol.values[~reach]).all()
    assert _proper_from(mdp, sol.policy)[reach].all()
    np.testing.assert_allclose(_value(mdp, sol.policy, mdp.rewards, reach)[reach], best[reach], atol=1e-9)
    # Q agrees with V on the policy's actions.
    live = np.flatnonzero(reach & ~mdp.terminal)
    np.testing.assert_allclose(sol.q[live, sol.policy[live]], sol.values[live], atol=1e-9)


@SETTINGS
@given(goal_mdps(), st.integers(0, 2**32 - 1))
def test_ssp_policy_evaluation_of_any_policy(mdp: TabularMDP, seed: int) -> None:
    """Exact where the policy is proper, -inf where it may never arrive."""
    rng = np.random.default_rng(seed)
    policy = np.array([rng.choice(np.flatnonzero(row)) for row in mdp.action_mask])
    proper = _proper_from(mdp, policy)
    v = ssp_policy_evaluation(mdp, policy)
    np.testing.assert_allclose(v[proper], _value(mdp, policy, mdp.rewards, proper)[proper], atol=1e-9)
    assert np.isneginf(v[~proper]).all()


@SETTINGS
@given(goal_mdps(), st.integers(0, 2**32 - 1))
def test_lexicographic_ssp_slack_zero_never_loses_primary_value(mdp: TabularMDP, seed: int) -> None:
    r1 = mdp.rewards
    r2 = -np.random.default_rng(seed).random(r1.shape)
    lex = lexicographic_ssp(mdp, [r1, r2], [0.0])
    reach, best = _enumerate(mdp, r1)
    assert _proper_from(mdp, lex.policy)[reach].all()
    np.testing.assert_allclose(_value(mdp, lex.policy, r1, reach)[reach], best[reach], atol=1e-8)
    # Among the primary-optimal proper policies, the secondary is the best one.
    _, best2 = _enumerate(mdp.with_action_mask(lex.action_masks[1]), r2)
    np.testing.assert_allclose(lex.solutions[1].values[reach], best2[reach], atol=1e-8)


@SETTINGS
@given(goal_mdps(), st.floats(0.0, 2.0), st.integers(0, 2**32 - 1))
def test_lexicographic_ssp_loss_is_bounded_by_slack_times_steps(
    mdp: TabularMDP, slack: float, seed: int
) -> None:
    """V_1 - V_1^pi = E_pi[sum of per-step Q_1 gaps] <= slack * E_pi[steps to the goal]."""
    r1 = mdp.rewards
    r2 = -np.random.default_rng(seed).random(r1.shape)
    lex = lexicographic_ssp(mdp, [r1, r2], [slack])
    reach = np.isfinite(lex.solutions[0].values)
    assert _proper_from(mdp, lex.policy)[reach].all()
    achieved = _value(mdp, lex.policy, r1, reach)
    steps = -_value(mdp, lex.policy, np.where(mdp.terminal[:, None], 0.0, -1.0) * np.ones_like(r1), reach)
    best = lex.solutions[0].values
    assert (achieved[reach] >= best[reach] - slack * steps[reach] - 1e-8).all()
    # The restricted set is nested and keeps a valid action everywhere.
    assert not (lex.action_masks[1] & ~lex.action_masks[0]).any()
    assert (lex.action_masks[1].any(axis=1) | mdp.terminal).all()


def _loop_or_cross(flags: int) -> TabularMDP:
    """A line s0 - s1 - ... - s_flags - goal: every step forward crosses a flagged pair; each state
    may also stay put (a zero-violation loop)."""
    n = flags + 2
    t = np.zeros((n, 2, n))
    for s in range(n - 1):
        t[s, 0, s + 1] = 1.0
        t[s, 1, s] = 1.0
    t[n - 1, :, n - 1] = 1.0
    r = np.where(np.arange(n)[:, None] < n - 1, -1.0, 0.0) * np.ones((1, 2))
    terminal = np.arange(n) == n - 1
    return from_dense(t, r, terminal=terminal, discount=0.99)


def test_ssp_crosses_where_the_discounted_objective_loops() -> None:
    """Issue 10's cause: with gamma 0.99 and a 0.01 step cost, looping forever costs 1 on o_C, less
    than crossing two flagged pairs, so the discounted LMDP never arrives; the SSP one does."""
    mdp = _loop_or_cross(flags=3)
    flagged = np.zeros_like(mdp.rewards)
    flagged[:3, 0] = 1.0
    o_c = -flagged - 0.01
    o_c[mdp.terminal] = 0.0
    discounted = lexicographic(mdp, [o_c, mdp.rewards], [0.0]).policy
    assert discounted[0] == 1  # stays put forever
    ssp = lexicographic_ssp(mdp, [o_c, mdp.rewards], [0.0])
    assert ssp.policy[:4].tolist() == [0, 0, 0, 0]
    np.testing.assert_allclose(ssp.solutions[0].values[:4], [-3.04, -2.03, -1.02, -0.01])


def test_zero_cost_loops_do_not_make_optimal_policies_improper() -> None:
    """Pure violations (no step cost): every stay-put loop costs 0 and ties with nothing better
    than crossing; the solver still returns the proper policy (and V = minus the crossings)."""
    mdp = _loop_or_cross(flags=2)
    o_c = np.zeros_like(mdp.rewards)
    o_c[:2, 0] = -1.0
    lex = lexicographic_ssp(mdp, [o_c, np.zeros_like(o_c)], [0.0])
    assert lex.policy[:3].tolist() == [0, 0, 0]
    np.testing.assert_allclose(lex.solutions[0].values, [-2.0, -1.0, 0.0, 0.0])


def test_trap_states_are_outside_w_and_avoided() -> None:
    """s0 may go to the goal w.p. 0.5 (else a trap) or take a longer sure way through s1."""
    t = np.zeros((4, 2, 4))
    t[0, 0, [2, 3]] = 0.5  # gamble: goal or trap
    t[0, 1, 1] = 1.0
    t[1, :, 2] = 1.0
    t[2, :, 2] = 1.0
    t[3, :, 3] = 1.0  # trap: no way out
    r = np.array([[-1.0, -1.0], [-5.0, -5.0], [0.0, 0.0], [-1.0, -1.0]])
    mdp = from_dense(t, r, terminal=np.array([False, False, True, False]))
    wr = goal_reach(mdp)
    assert wr.reach.tolist() == [True, True, True, False]
    assert wr.action_mask[0].tolist() == [False, True]
    sol = ssp_policy_iteration(mdp)
    assert sol.policy[0] == 1
    np.testing.assert_allclose(sol.values[:3], [-6.0, -5.0, 0.0])
    assert np.isneginf(sol.values[3]) and np.isneginf(sol.q[0, 0])


def test_chain_values_match_sparse_lu_with_large_components(monkeypatch: pytest.MonkeyPatch) -> None:
    """The component-wise evaluation and the sparse LU fallback give the same values."""
    rng = np.random.default_rng(3)
    n, a, k = 300, 3, 3
    succ = rng.integers(0, n, size=(n, a, k))
    prob = rng.dirichlet(np.ones(k), size=(n, a))
    terminal = np.zeros(n, bool)
    terminal[:5] = True
    mdp = TabularMDP(Transitions(succ, prob), -rng.random((n, a)), terminal, np.ones((n, a), bool), 0.9)
    wr = goal_reach(mdp)
    live = wr.reach & ~mdp.terminal
    v_chain = solvers._proper_values(mdp, mdp.rewards, wr.policy, live)
    monkeypatch.setattr(solvers, "CHAIN_BLOCK", 1)
    v_lu = solvers._proper_values(mdp, mdp.rewards, wr.policy, live)
    np.testing.assert_allclose(v_chain, v_lu, rtol=1e-10, atol=1e-10)
    assert (v_chain[live] < 0).all()


def test_improper_policy_evaluation_is_refused() -> None:
    mdp = _loop_or_cross(flags=1)
    live = ~mdp.terminal
    with pytest.raises(RuntimeError, match="not proper"):
        solvers._proper_values(mdp, mdp.rewards, np.array([1, 1, 0]), live)


def test_ssp_input_errors() -> None:
    mdp = _loop_or_cross(flags=1)
    with pytest.raises(ValueError, match="rewards <= 0"):
        lexicographic_ssp(mdp, [-mdp.rewards, mdp.rewards], [0.0])
    with pytest.raises(ValueError, match="one slack"):
        lexicographic_ssp(mdp, [mdp.rewards, mdp.rewards], [])
    with pytest.raises(ValueError, match="non-negative"):
        lexicographic_ssp(mdp, [mdp.rewards, mdp.rewards], [-0.1])


def test_lexicographic_ssp_is_deterministic() -> None:
    rng = np.random.default_rng(0)
    n, a, k = 500, 4, 3
    succ = rng.integers(0, n, size=(n, a, k))
    prob = rng.dirichlet(np.ones(k), size=(n, a))
    terminal = rng.random(n) < 0.05
    r1 = -(rng.random((n, a)) < 0.2).astype(float)
    mdp = TabularMDP(Transitions(succ, prob), -np.ones((n, a)), terminal, np.ones((n, a), bool), 0.9)
    x = lexicographic_ssp(mdp, [r1, mdp.rewards], [0.1])
    y = lexicographic_ssp(mdp, [r1, mdp.rewards], [0.1])
    assert x.policy.tobytes() == y.policy.tobytes()
    assert x.solutions[1].values.tobytes() == y.solutions[1].values.tobytes()


@SETTINGS
@given(goal_mdps(), st.integers(0, 2**32 - 1))
def test_a_closed_set_solves_alone(mdp: TabularMDP, seed: int) -> None:
    """What a set of states can reach (``closure``) depends on nothing else: its restricted MDP has
    the full MDP's optimal values there (the deployment solves W's complement this way)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import breadth_first_order

    rng = np.random.default_rng(seed)
    start = rng.random(mdp.num_states) < 0.4
    closed = mdp.closure(start)
    # reference: breadth-first search from a virtual source joined to the start states, over the
    # edges of valid actions with positive probability
    n, t = mdp.num_states, mdp.transitions
    edge = mdp.action_mask[..., None] & (t.probabilities > 0)
    src = np.broadcast_to(np.arange(n)[:, None, None], edge.shape)[edge]
    dst = t.successors[edge]
    src, dst = np.concatenate([src, np.full(start.sum(), n)]), np.concatenate([dst, np.flatnonzero(start)])
    graph = csr_matrix((np.ones(len(src)), (src, dst)), shape=(n + 1, n + 1))
    expected = np.zeros(n + 1, bool)
    expected[breadth_first_order(graph, n, return_predecessors=False)] = True
    np.testing.assert_array_equal(closed, expected[:n])
    if not closed.any():
        return
    sub = mdp.restricted(closed)
    assert sub.num_states == int(closed.sum())
    full = solvers.solve(mdp, tol=1e-10)
    np.testing.assert_allclose(solvers.solve(sub, tol=1e-10).values, full.values[closed], atol=1e-8)


def test_a_set_that_is_not_closed_is_refused() -> None:
    t = np.zeros((3, 1, 3))
    t[0, 0, 1] = t[1, 0, 2] = t[2, 0, 2] = 1.0  # 0 -> 1 -> 2 (absorbing)
    mdp = from_dense(t, -np.ones((3, 1)), terminal=np.array([False, False, True]))
    assert mdp.closure(np.array([False, True, False])).tolist() == [False, True, True]
    with pytest.raises(ValueError, match="not closed"):
        mdp.restricted(np.array([True, True, False]))


def test_masked_actions_and_empty_slots_do_not_leave_a_closed_set() -> None:
    """State 1 loops on its valid action; its masked action and a zero-probability slot lead to 0."""
    succ = np.array([[[1, 1]], [[1, 0]], [[2, 2]]]).repeat(2, axis=1)
    succ[1, 1] = [0, 0]  # the masked action of state 1
    prob = np.array([[[1.0, 0.0]], [[1.0, 0.0]], [[1.0, 0.0]]]).repeat(2, axis=1)
    mask = np.array([[True, True], [True, False], [True, True]])
    mdp = TabularMDP(Transitions(succ, prob), -np.ones((3, 2)), np.array([False, False, True]), mask, 0.9)
    assert mdp.closure(np.array([False, True, False])).tolist() == [False, True, False]
    sub = mdp.restricted(np.array([False, True, False]))
    assert sub.num_states == 1 and (sub.transitions.successors == 0).all()  # its own index
    np.testing.assert_allclose(solvers.solve(sub).values, [-10.0], atol=1e-5)


def test_a_state_outside_w_that_can_reach_the_goal_takes_the_discounted_policy() -> None:
    """s0 gambles (goal or trap, w.p. 1/2 each) or waits: it is outside W, and its closure holds the
    goal (in W) and the trap; its deployed action is the discounted policy's on the whole MDP."""
    from av_clpf.core.config import DeployConfig
    from av_clpf.core.deployment import _discounted_policy, deployment_policy

    t = np.zeros((3, 2, 3))
    t[0, 0, [1, 2]] = 0.5  # gamble
    t[0, 1, 0] = 1.0  # wait
    t[1, :, 1] = 1.0  # goal
    t[2, :, 2] = 1.0  # trap
    r = np.array([[-1.0, -0.5], [0.0, 0.0], [-1.0, -1.0]])
    mdp = from_dense(t, r, terminal=np.array([False, True, False]))
    assert goal_reach(mdp).reach.tolist() == [False, True, False]
    assert mdp.closure(np.array([True, False, False])).tolist() == [True, True, True]
    c = np.zeros((3, 2))
    c[0, 1] = 1.0  # waiting is flagged
    cfg = DeployConfig()
    policy = deployment_policy(mdp, c, cfg)
    np.testing.assert_array_equal(policy[[0, 2]], _discounted_policy(mdp, c, cfg)[[0, 2]])
    assert policy[0] == 0  # the flagged wait loses under constraints first
