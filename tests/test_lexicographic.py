"""Slack semantics of the lexicographic MDP (Section III), as properties over small random MDPs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from av_clpf.core.mdp import TabularMDP, Transitions
from av_clpf.core.solvers import lexicographic, policy_evaluation, solve

TOL = 1e-9
SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)


@st.composite
def lmdps(draw: st.DrawFn) -> tuple[TabularMDP, np.ndarray, np.ndarray]:
    """A small MDP (masks, terminals) with a coarse primary reward, so that primary ties are common."""
    n = draw(st.integers(2, 7))
    a = draw(st.integers(2, 4))
    k = draw(st.integers(1, 3))
    discount = draw(st.sampled_from([0.5, 0.9, 0.95]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    succ = rng.integers(0, n, size=(n, a, k))
    prob = rng.dirichlet(np.ones(k), size=(n, a))
    mask = rng.random((n, a)) < 0.75
    mask[np.arange(n), rng.integers(0, a, n)] = True
    terminal = rng.random(n) < 0.2
    primary = rng.integers(-2, 1, size=(n, a)).astype(float)
    secondary = rng.normal(size=(n, a))
    mdp = TabularMDP(Transitions(succ, prob), primary, terminal, mask, discount)
    return mdp, primary, secondary


def _restricted_policy(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Some deterministic policy using only actions in ``mask``."""
    return np.array([rng.choice(np.flatnonzero(row)) for row in mask])


@SETTINGS
@given(lmdps())
def test_slack_zero_never_loses_primary_value(case: tuple[TabularMDP, np.ndarray, np.ndarray]) -> None:
    mdp, r1, r2 = case
    lex = lexicographic(mdp, [r1, r2], [0.0], tol=TOL)
    best = solve(mdp.with_rewards(r1), tol=TOL).values
    achieved = policy_evaluation(mdp, lex.policy, rewards=r1, tol=TOL)
    np.testing.assert_allclose(achieved, best, atol=1e-6)


@SETTINGS
@given(lmdps(), st.floats(0.0, 3.0))
def test_primary_loss_is_bounded_by_slack(
    case: tuple[TabularMDP, np.ndarray, np.ndarray], slack: float
) -> None:
    """Each kept action gives up at most delta of Q_1, so V_1 loses at most delta / (1 - gamma)."""
    mdp, r1, r2 = case
    lex = lexicographic(mdp, [r1, r2], [slack], tol=TOL)
    best = solve(mdp.with_rewards(r1), tol=TOL).values
    achieved = policy_evaluation(mdp, lex.policy, rewards=r1, tol=TOL)
    assert (achieved >= best - (slack + 4 * TOL) / (1.0 - mdp.discount) - 1e-6).all()


@SETTINGS
@given(lmdps(), st.floats(0.0, 2.0), st.floats(0.0, 2.0))
def test_restricted_sets_are_nested_and_secondary_optimum_monotone(
    case: tuple[TabularMDP, np.ndarray, np.ndarray], d1: float, d2: float
) -> None:
    mdp, r1, r2 = case
    small, large = sorted((d1, d2))
    tight = lexicographic(mdp, [r1, r2], [small], tol=TOL)
    loose = lexicographic(mdp, [r1, r2], [large], tol=TOL)
    assert not (tight.action_masks[1] & ~loose.action_masks[1]).any()
    assert (tight.action_masks[1] <= mdp.action_mask).all()
    np.testing.assert_array_equal(tight.action_masks[0], mdp.action_mask)
    # More slack: a larger action set, so a secondary optimum at least as good.
    assert (loose.solutions[1].values >= tight.solutions[1].values - 2 * TOL).all()
    # Every state keeps a valid action, and terminal states keep their own set.
    assert (tight.action_masks[1].any(axis=1) | mdp.terminal).all()
    np.testing.assert_array_equal(tight.action_masks[1][mdp.terminal], mdp.action_mask[mdp.terminal])


@SETTINGS
@given(lmdps(), st.integers(0, 2**32 - 1))
def test_slack_zero_secondary_beats_every_primary_optimal_policy(
    case: tuple[TabularMDP, np.ndarray, np.ndarray], seed: int
) -> None:
    """No policy over A_2 (e.g. a primary-optimal greedy policy, other tie-breaks) does better on R_2."""
    mdp, r1, r2 = case
    lex = lexicographic(mdp, [r1, r2], [0.0], tol=TOL)
    greedy = solve(mdp.with_rewards(r1), tol=TOL).policy
    assert lex.action_masks[1][np.arange(mdp.num_states), greedy].all()
    ours = policy_evaluation(mdp, lex.policy, rewards=r2, tol=TOL)
    rng = np.random.default_rng(seed)
    for pol in (greedy, _restricted_policy(lex.action_masks[1], rng)):
        theirs = policy_evaluation(mdp, pol, rewards=r2, tol=TOL)
        assert (ours >= theirs - 1e-6).all()


@SETTINGS
@given(lmdps())
def test_lexicographic_is_deterministic(case: tuple[TabularMDP, np.ndarray, np.ndarray]) -> None:
    mdp, r1, r2 = case
    a = lexicographic(mdp, [r1, r2, -r1], [0.5, 0.0], tol=1e-6)
    b = lexicographic(mdp, [r1, r2, -r1], [0.5, 0.0], tol=1e-6)
    assert a.policy.tobytes() == b.policy.tobytes()
    for x, y in zip(a.solutions, b.solutions, strict=True):
        assert x.values.tobytes() == y.values.tobytes()


def test_hand_checked_tie_break_by_secondary() -> None:
    """Two self-loops equally good for R_1; R_2 prefers the second, a third is worse on R_1 by 0.5."""
    succ = np.zeros((1, 3, 1), dtype=np.int64)
    prob = np.ones((1, 3, 1))
    mdp = TabularMDP(Transitions(succ, prob), np.zeros((1, 3)), np.array([False]), np.ones((1, 3), bool), 0.5)
    r1 = np.array([[1.0, 1.0, 0.5]])
    r2 = np.array([[0.0, 1.0, 5.0]])
    # Q_1 = r1 + 0.5 * 2 = [2, 2, 1.5]: the third action costs 0.5 of Q_1.
    lex = lexicographic(mdp, [r1, r2], [0.0], tol=TOL)
    assert lex.action_masks[1].tolist() == [[True, True, False]]
    assert lex.policy.tolist() == [1]
    assert lexicographic(mdp, [r1, r2], [0.49], tol=TOL).policy.tolist() == [1]
    assert lexicographic(mdp, [r1, r2], [0.5], tol=TOL).policy.tolist() == [2]
    # A primary gap far below any slack of interest still counts with slack 0.
    r1_close = np.array([[1.0, 1.0, 1.0 - 1e-5]])
    kept = lexicographic(mdp, [r1_close, r2], [0.0], tol=TOL).action_masks[1]
    assert kept.tolist() == [[True, True, False]]
    assert lexicographic(mdp, [r1_close, r2], [1e-5], tol=TOL).policy.tolist() == [2]


def test_lexicographic_input_errors() -> None:
    succ = np.zeros((1, 2, 1), dtype=np.int64)
    mdp = TabularMDP(
        Transitions(succ, np.ones((1, 2, 1))), np.zeros((1, 2)), np.array([False]), np.ones((1, 2), bool), 0.5
    )
    with pytest.raises(ValueError, match="one slack"):
        lexicographic(mdp, [mdp.rewards, mdp.rewards], [])
    with pytest.raises(ValueError, match="non-negative"):
        lexicographic(mdp, [mdp.rewards, mdp.rewards], [-1.0])
