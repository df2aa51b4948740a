"""Solvers against hand-solvable MDPs, against each other, against mdpsolver, and for determinism."""

from __future__ import annotations

import mdpsolver
import numba
import numpy as np
import pytest

from av_clpf.core import solvers
from av_clpf.core.mdp import TabularMDP, Transitions, from_dense, random_sparse_mdp
from av_clpf.core.solvers import (
    modified_policy_iteration,
    policy_evaluation,
    policy_iteration,
    scalarize,
    solve,
    value_iteration,
)

METHODS = ("mpi", "pi", "vi")
TOL = 1e-9


def _chain(discount: float = 0.9) -> TabularMDP:
    """s0 -> s1 -> s2 (terminal), reward -1 per step; a second action stays put at reward -3."""
    t = np.zeros((3, 2, 3))
    t[0, 0, 1] = t[1, 0, 2] = 1.0
    t[0, 1, 0] = t[1, 1, 1] = 1.0
    t[2, :, 2] = 1.0
    r = np.array([[-1.0, -3.0], [-1.0, -3.0], [0.0, 0.0]])
    return from_dense(t, r, terminal=np.array([False, False, True]), discount=discount)


def _messy(seed: int, n: int = 60, a: int = 5, k: int = 3, discount: float = 0.95) -> TabularMDP:
    """A random sparse MDP with masked actions and terminal states."""
    rng = np.random.default_rng(seed)
    base = random_sparse_mdp(n, a, k, rng, discount=discount)
    mask = rng.random((n, a)) < 0.7
    mask[np.arange(n), rng.integers(0, a, n)] = True
    terminal = rng.random(n) < 0.1
    rewards = rng.normal(size=(n, a))
    return TabularMDP(base.transitions, rewards, terminal, mask, discount)


@pytest.mark.parametrize("method", METHODS)
def test_chain_closed_form(method: str) -> None:
    g = 0.9
    sol = solve(_chain(g), tol=TOL, method=method)
    np.testing.assert_allclose(sol.values, [-1.0 - g, -1.0, 0.0], atol=1e-8)
    assert sol.policy[:2].tolist() == [0, 0]
    # Q(s0, stay) = -3 + g V(s0); Q(s1, stay) = -3 + g V(s1)
    np.testing.assert_allclose(sol.q[0], [-1.0 - g, -3.0 + g * (-1.0 - g)], atol=1e-8)
    np.testing.assert_allclose(sol.q[1], [-1.0, -3.0 - g], atol=1e-8)
    np.testing.assert_array_equal(sol.q[2], [0.0, 0.0])


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(("p", "g"), [(0.5, 0.9), (0.9, 0.99), (0.0, 0.5)])
def test_stochastic_self_loop_geometric_value(method: str, p: float, g: float) -> None:
    """Reward 1 and stay w.p. p, else absorb: V = 1 / (1 - g p)."""
    t = np.zeros((2, 1, 2))
    t[0, 0] = [p, 1.0 - p]
    t[1, 0, 1] = 1.0
    mdp = from_dense(t, np.array([[1.0], [7.0]]), terminal=np.array([False, True]), discount=g)
    sol = solve(mdp, tol=TOL, method=method)
    np.testing.assert_allclose(sol.values, [1.0 / (1.0 - g * p), 0.0], atol=1e-8)


@pytest.mark.parametrize("method", METHODS)
def test_self_loop_beats_exit(method: str) -> None:
    """Loop forever at reward 1 (worth 1 / (1 - g) = 10) or take 5 once and absorb."""
    t = np.zeros((2, 2, 2))
    t[0, 0, 0] = t[0, 1, 1] = 1.0
    t[1, :, 1] = 1.0
    mdp = from_dense(t, np.array([[1.0, 5.0], [0.0, 0.0]]), terminal=np.array([False, True]), discount=0.9)
    sol = solve(mdp, tol=TOL, method=method)
    np.testing.assert_allclose(sol.values, [10.0, 0.0], atol=1e-8)
    assert sol.policy[0] == 0
    np.testing.assert_allclose(sol.q[0], [10.0, 5.0], atol=1e-8)


@pytest.mark.parametrize("method", METHODS)
def test_masked_action_is_never_chosen(method: str) -> None:
    """The masked action would pay 100; the valid ones pay 1 and 2 (self-loops)."""
    t = np.zeros((1, 3, 1))
    t[0, :, 0] = 1.0
    mask = np.array([[True, False, True]])
    mdp = from_dense(t, np.array([[1.0, 100.0, 2.0]]), action_mask=mask, discount=0.5)
    sol = solve(mdp, tol=TOL, method=method)
    assert sol.policy.tolist() == [2]
    np.testing.assert_allclose(sol.values, [4.0], atol=1e-8)
    assert sol.q[0, 1] == -np.inf
    np.testing.assert_allclose(sol.q[0, [0, 2]], [1.0 + 0.5 * 4.0, 4.0], atol=1e-8)


@pytest.mark.parametrize("method", METHODS)
def test_terminal_state_is_absorbing_with_zero_value(method: str) -> None:
    """A terminal state's own reward (and its first action being masked) is ignored."""
    t = np.zeros((2, 2, 2))
    t[0, :, 1] = 1.0
    t[1, :, 0] = 1.0  # would leave the terminal state if it were not absorbing
    r = np.array([[-2.0, -5.0], [50.0, 50.0]])
    mask = np.array([[True, True], [False, True]])
    mdp = from_dense(t, r, terminal=np.array([False, True]), action_mask=mask, discount=0.9)
    sol = solve(mdp, tol=TOL, method=method)
    np.testing.assert_array_equal(sol.values, [-2.0, 0.0])
    assert sol.policy.tolist() == [0, 1]
    np.testing.assert_array_equal(sol.q[1], [-np.inf, 0.0])
    np.testing.assert_allclose(policy_evaluation(mdp, np.array([1, 1])), [-5.0, 0.0], atol=1e-8)


def test_policy_evaluation_closed_form() -> None:
    g = 0.9
    v = policy_evaluation(_chain(g), np.array([1, 0, 0]), tol=1e-10)
    # s1 exits at -1; s0 stays forever at -3.
    np.testing.assert_allclose(v, [-3.0 / (1.0 - g), -1.0, 0.0], atol=1e-8)
    v = policy_evaluation(_chain(g), np.array([0, 0, 0]), rewards=np.full((3, 2), 2.0), tol=1e-10)
    np.testing.assert_allclose(v, [2.0 + 2.0 * g, 2.0, 0.0], atol=1e-8)


@pytest.mark.parametrize("seed", range(6))
def test_solvers_agree_with_each_other_and_policy_evaluation(seed: int) -> None:
    mdp = _messy(seed)
    sols = {m: solve(mdp, tol=1e-8, method=m) for m in METHODS}
    ref = sols["vi"]
    for m, sol in sols.items():
        np.testing.assert_allclose(sol.values, ref.values, atol=2e-8, err_msg=m)
        valid_q = np.where(mdp.action_mask, sol.q, 0.0)
        np.testing.assert_allclose(valid_q, np.where(mdp.action_mask, ref.q, 0.0), atol=2e-8, err_msg=m)
        assert mdp.action_mask[np.arange(mdp.num_states), sol.policy].all()
        v_pi = policy_evaluation(mdp, sol.policy, tol=1e-10)
        np.testing.assert_allclose(v_pi, ref.values, atol=1e-6, err_msg=m)
        assert (sol.values[mdp.terminal] == 0.0).all()


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("tol", [1e-2, 1e-4])
def test_returned_values_are_within_tol(method: str, tol: float) -> None:
    mdp = _messy(11, discount=0.99)
    exact = value_iteration(mdp, tol=1e-11).values
    sol = solve(mdp, tol=tol, method=method)
    assert np.abs(sol.values - exact).max() <= tol


@pytest.mark.parametrize("method", METHODS)
def test_q_is_consistent_with_values_and_policy(method: str) -> None:
    mdp = _messy(3)
    sol = solve(mdp, tol=1e-6, method=method)
    np.testing.assert_array_equal(sol.q.max(axis=1), sol.values)
    np.testing.assert_array_equal(sol.q[np.arange(mdp.num_states), sol.policy], sol.values)
    assert (sol.q[~mdp.action_mask] == -np.inf).all()


def test_mpi_warm_start_and_sweep_ratio() -> None:
    mdp = _messy(5, discount=0.99)
    ref = value_iteration(mdp, tol=1e-10)
    for ratio in (0.0, 0.01, 0.5, 1.0):
        sol = modified_policy_iteration(mdp, tol=1e-8, sweep_ratio=ratio)
        np.testing.assert_allclose(sol.values, ref.values, atol=1e-8)
    warm = modified_policy_iteration(mdp, tol=1e-8, initial_values=ref.values)
    assert warm.iterations <= 2
    np.testing.assert_allclose(warm.values, ref.values, atol=1e-8)
    cold = modified_policy_iteration(mdp, tol=1e-8, initial_values=np.zeros(mdp.num_states))
    np.testing.assert_allclose(cold.values, ref.values, atol=1e-8)


def test_iteration_cap_returns_uncorrected_iterate() -> None:
    mdp = _messy(2, discount=0.99)
    sol = value_iteration(mdp, tol=1e-12, max_iterations=3)
    assert sol.iterations == 3
    assert policy_iteration(mdp, tol=1e-8).iterations < value_iteration(mdp, tol=1e-8).iterations


def test_against_mdpsolver() -> None:
    mdp = random_sparse_mdp(300, 4, 3, np.random.default_rng(7), discount=0.95)
    t = mdp.transitions
    m = mdpsolver.model()
    m.mdp(
        discount=0.95,
        rewards=mdp.rewards.tolist(),
        tranMatProbs=t.probabilities.tolist(),
        tranMatColumns=t.successors.tolist(),
    )
    m.solve(algorithm="pi", tolerance=1e-9, parallel=False)
    theirs = np.array(m.getValueVector())
    for method in METHODS:
        sol = solve(mdp, tol=1e-9, method=method)
        np.testing.assert_allclose(sol.values, theirs, atol=1e-6, err_msg=method)
        gap = np.sort(sol.q, axis=1)
        clear = gap[:, -1] - gap[:, -2] > 1e-6
        np.testing.assert_array_equal(sol.policy[clear], np.array(m.getPolicy())[clear])


def _bits(sol: solvers.Solution) -> tuple[bytes, bytes, bytes]:
    return sol.values.tobytes(), sol.q.tobytes(), sol.policy.tobytes()


@pytest.mark.parametrize("method", METHODS)
def test_deterministic_across_threads_and_kernels(method: str) -> None:
    # Large enough that the default picks the parallel kernels.
    mdp = random_sparse_mdp(12_000, 4, 3, np.random.default_rng(1), discount=0.95)
    assert mdp.num_states * mdp.num_actions * 3 >= solvers.PARALLEL_MIN_ENTRIES
    mdp = TabularMDP(
        mdp.transitions,
        mdp.rewards,
        np.arange(12_000) % 97 == 0,
        np.arange(12_000 * 4).reshape(-1, 4) % 5 != 1,
        0.95,
    )
    first = _bits(solve(mdp, method=method))
    assert _bits(solve(mdp, method=method)) == first
    assert _bits(solve(mdp, method=method, parallel=False)) == first
    assert _bits(solve(mdp, method=method, parallel=True)) == first
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        assert _bits(solve(mdp, method=method, parallel=True)) == first
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        assert _bits(solve(mdp, method=method, parallel=True)) == first
    finally:
        numba.set_num_threads(before)
    pol = np.asarray(np.frombuffer(first[2], dtype=np.int64))
    v1 = policy_evaluation(mdp, pol, parallel=False)
    assert policy_evaluation(mdp, pol, parallel=True).tobytes() == v1.tobytes()


def test_input_errors() -> None:
    mdp = _chain()
    with pytest.raises(ValueError, match="unknown solver method"):
        solve(mdp, method="simplex")
    with pytest.raises(ValueError, match="out of range"):
        policy_evaluation(mdp, np.array([0, 2, 0]))
    with pytest.raises(ValueError, match="shape"):
        policy_evaluation(mdp, np.array([0, 0]))
    with pytest.raises(ValueError, match="initial_values"):
        value_iteration(mdp, initial_values=np.zeros(2))


def test_zero_initial_values_with_negative_rewards() -> None:
    """V = 0 is an upper bound here (rewards <= 0); the myopic first step must still converge."""
    mdp = _chain(0.99)
    for fn in (modified_policy_iteration, value_iteration):
        sol = fn(mdp, tol=1e-9, initial_values=np.zeros(3))
        np.testing.assert_allclose(sol.values, [-1.99, -1.0, 0.0], atol=1e-8)


def test_transitions_padding_is_ignored() -> None:
    """Padding slots (probability 0, pointing anywhere valid) must not leak into values."""
    succ = np.array([[[1, 0, 0]], [[1, 1, 1]]])
    prob = np.array([[[1.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]]])
    mdp = TabularMDP(
        Transitions(succ, prob),
        np.array([[1.0], [2.0]]),
        np.array([False, False]),
        np.ones((2, 1), bool),
        0.5,
    )
    np.testing.assert_allclose(solve(mdp, tol=TOL).values, [1.0 + 0.5 * 4.0, 4.0], atol=1e-8)


def test_scalarize() -> None:
    r1, r2 = np.ones((2, 2)), np.arange(4.0).reshape(2, 2)
    np.testing.assert_array_equal(scalarize([r1, r2], [0.25, 0.75]), 0.25 + 0.75 * r2)
    with pytest.raises(ValueError):
        scalarize([r1], [0.5, 0.5])


def test_bench_encoding_of_masks_and_terminals_for_mdpsolver() -> None:
    """The benchmark's mdpsolver encoding (masked actions copied, terminals as self-loops) keeps V*."""
    from av_clpf.experiments.bench import _mdpsolver_lists, format_solver_bench

    mdp = _messy(4, n=80)
    rewards, prob, succ = _mdpsolver_lists(mdp)
    m = mdpsolver.model()
    m.mdp(discount=mdp.discount, rewards=rewards, tranMatProbs=prob, tranMatColumns=succ)
    m.solve(algorithm="pi", tolerance=1e-9, parallel=False)
    np.testing.assert_allclose(np.array(m.getValueVector()), solve(mdp, tol=1e-9).values, atol=1e-6)
    row = {"solver": "x", "seconds": 0.5, "iterations": None}
    rows = [row, {**row, "build_seconds": 1.0, "warm_seconds": 0.1}]
    entry = {
        "shape": (1, 2, 3),
        "discount": 0.9,
        "rows": rows,
        "fastest": ("x", "x"),
        "ratio": 1.0,
        "max_value_diff": 0.0,
        "to_list_seconds": 0.0,
    }
    text = format_solver_bench({"tol": 1e-6, "repeats": 1, "notes": ["n"], "mdps": {"m": entry}})
    assert "note: n" in text and "ratio x / x = 1.000" in text


def test_width_ends_each_row_at_its_last_probability() -> None:
    """``Transitions.width`` keeps a zero inside a row (only trailing padding is skipped), and the
    width-limited kernels give the values of the CSR product's value iteration."""
    rng = np.random.default_rng(7)
    n, a, k = 40, 4, 6
    succ = rng.integers(0, n, size=(n, a, k))
    prob = rng.random((n, a, k))
    widths = rng.integers(1, k + 1, size=(n, a))
    prob[np.arange(k)[None, None, :] >= widths[..., None]] = 0.0
    prob[0, 0, :3] = [0.5, 0.0, 0.5]  # a zero inside a row
    prob[0, 0, 3:] = 0.0
    widths[0, 0] = 3
    prob /= prob.sum(axis=-1, keepdims=True)
    t = Transitions(succ, prob)
    np.testing.assert_array_equal(t.width, widths)
    rewards = rng.normal(size=(n, a))
    mdp = TabularMDP(t, rewards, np.zeros(n, bool), np.ones((n, a), bool), 0.9)
    v = np.zeros(n)
    for _ in range(400):
        v = (rewards + 0.9 * t.expectation(v)).max(axis=1)
    q = rewards + 0.9 * t.expectation(v)
    for method in METHODS:
        sol = solve(mdp, tol=1e-10, method=method)
        np.testing.assert_allclose(sol.values, v, atol=1e-8)
        np.testing.assert_allclose(sol.q, q, atol=1e-8)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("block", [solvers.CHAIN_BLOCK, 1])
def test_mpi_with_chain_evaluation_solves_the_mdp(seed: int, block: int, monkeypatch) -> None:
    """evaluation="chain": each greedy policy evaluated exactly through its chain's components
    (dense solves of the cycles of a random MDP; with CHAIN_BLOCK 1 every cycle falls back to
    sweeps), to the optimal values and policy."""
    monkeypatch.setattr(solvers, "CHAIN_BLOCK", block)
    mdp = _messy(seed, discount=0.99)
    ref = value_iteration(mdp, tol=1e-11)
    sol = modified_policy_iteration(mdp, tol=1e-8, evaluation="chain")
    np.testing.assert_allclose(sol.values, ref.values, atol=1e-8)
    np.testing.assert_array_equal(sol.policy, ref.policy)
    assert sol.iterations < modified_policy_iteration(mdp, tol=1e-8).iterations or block == 1
    with pytest.raises(ValueError, match="evaluation"):
        modified_policy_iteration(mdp, evaluation="exact")


def test_gauss_solve_matches_lapack_and_refuses_a_singular_matrix() -> None:
    from av_clpf.core import _kernels

    rng = np.random.default_rng(3)
    for m in (1, 2, 7, 40):
        a = np.eye(m) - 0.9 * rng.random((m, m)) / m
        a[[0, -1]] = a[[-1, 0]]  # a row swap for the pivoting
        b = rng.normal(size=m)
        x, ok = _kernels._gauss_solve_serial(a.copy(), b.copy())
        assert ok
        np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-12, atol=1e-12)
    _, ok = _kernels._gauss_solve_serial(np.array([[1.0, 2.0], [2.0, 4.0]]), np.ones(2))
    assert not ok
