"""Theorem 1, checked empirically on random finite-horizon MDPs.

The proof uses |V_c^pi - V_c-hat^pi| <= alpha T V_c^pi (eqs. 17, 18) for pi* and pi-hat*.
Where those premises hold, the bound V_c^{pi-hat*} <= (1 + alpha T)/(1 - alpha T) V_c^{pi*}
must follow; without them the unconditional statement can fail (second test).
"""

from __future__ import annotations

import numpy as np


def finite_horizon(p: np.ndarray, cost: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Min expected cost over ``horizon`` steps: (V [S], non-stationary policy [T, S])."""
    v = np.zeros(p.shape[0])
    pol = np.zeros((horizon, p.shape[0]), np.int64)
    for t in reversed(range(horizon)):
        q = cost + p @ v
        pol[t] = q.argmin(axis=1)
        v = q.min(axis=1)
    return v, pol


def evaluate(p: np.ndarray, cost: np.ndarray, pol: np.ndarray) -> np.ndarray:
    s = np.arange(p.shape[0])
    v = np.zeros(p.shape[0])
    for t in reversed(range(len(pol))):
        v = cost[s, pol[t]] + p[s, pol[t]] @ v
    return v


def test_bound_holds_where_the_proof_premises_hold():
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(400):
        n, a, horizon = 6, 3, 4
        p = rng.dirichlet(np.ones(n) * 0.5, size=(n, a))
        c = rng.random((n, a)) < 0.4
        flips = rng.random((n, a)) < 0.04
        c_hat = c ^ flips
        alpha = flips.mean()
        if alpha * horizon >= 1:
            continue
        _, pi_star = finite_horizon(p, c.astype(float), horizon)
        _, pi_hat = finite_horizon(p, c_hat.astype(float), horizon)
        v_star = evaluate(p, c.astype(float), pi_star)
        v_hat_true = evaluate(p, c.astype(float), pi_hat)
        premise_18 = evaluate(p, c_hat.astype(float), pi_star) - v_star <= alpha * horizon * v_star + 1e-12
        premise_17 = (
            v_hat_true - evaluate(p, c_hat.astype(float), pi_hat) <= alpha * horizon * v_hat_true + 1e-12
        )
        ok = premise_17 & premise_18
        bound = (1 + alpha * horizon) / (1 - alpha * horizon) * v_star
        assert np.all(v_hat_true[ok] <= bound[ok] + 1e-9)
        checked += int(ok.sum())
    assert checked > 500


def test_unconditional_statement_has_counterexamples():
    # Two actions from state 0: a safe one, and one whose (s, a) is constrained but which
    # C-hat misses. pi* has zero violations; pi-hat* (indifferent under C-hat, picks the
    # first action) incurs one, beyond any finite multiple of 0.
    p = np.zeros((2, 2, 2))
    p[:, :, 1] = 1.0
    c = np.zeros((2, 2), bool)
    c[0, 0] = True
    c_hat = np.zeros((2, 2), bool)
    alpha, horizon = 1 / 4, 2
    assert alpha * horizon < 1
    _, pi_star = finite_horizon(p, c.astype(float), horizon)
    _, pi_hat = finite_horizon(p, c_hat.astype(float), horizon)
    v_star = evaluate(p, c.astype(float), pi_star)
    v_hat_true = evaluate(p, c.astype(float), pi_hat)
    assert v_star[0] == 0 and v_hat_true[0] == 1
