"""Numba kernels for the solvers' hot loops over the [S, A, K] transition layout.

Each state's row is computed by one thread in a fixed order, so results are
bit-identical whatever the thread count.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(parallel=True, cache=True)
def bellman_backup(succ, prob, rewards, mask, terminal, discount, values, q, write_q, policy, v_out):  # pragma: no cover
    """Q(s,a) = R(s,a) + gamma sum_k p V(succ); greedy policy and max into policy/v_out.

    Q itself is written only when ``write_q`` (it is memory traffic the loop does not need).
    """
    n_s, n_a, n_k = succ.shape
    for s in nb.prange(n_s):
        best = -np.inf
        best_a = 0
        if terminal[s]:
            if write_q:
                for a in range(n_a):
                    q[s, a] = 0.0 if mask[s, a] else -np.inf
            for a in range(n_a):
                if mask[s, a]:
                    best_a = a
                    break
            policy[s] = best_a
            v_out[s] = 0.0
            continue
        for a in range(n_a):
            if not mask[s, a]:
                if write_q:
                    q[s, a] = -np.inf
                continue
            acc = 0.0
            for k in range(n_k):
                acc += prob[s, a, k] * values[succ[s, a, k]]
            x = rewards[s, a] + discount * acc
            if write_q:
                q[s, a] = x
            if x > best:
                best = x
                best_a = a
        policy[s] = best_a
        v_out[s] = best


@nb.njit(parallel=True, cache=True)
def policy_rows(succ, prob, rewards, terminal, policy, out_succ, out_prob, out_r):  # pragma: no cover
    """Gather a policy's rows into contiguous [S, K] arrays; terminal rows are zeroed."""
    n_s, _, n_k = succ.shape
    for s in nb.prange(n_s):
        a = policy[s]
        live = not terminal[s]
        for k in range(n_k):
            out_succ[s, k] = succ[s, a, k]
            out_prob[s, k] = prob[s, a, k] if live else 0.0
        out_r[s] = rewards[s, a] if live else 0.0


@nb.njit(parallel=True, cache=True)
def policy_sweep(succ, prob, rewards, discount, values, v_out):  # pragma: no cover
    """One Jacobi sweep V'(s) = R_pi(s) + gamma sum_k p V(succ) on policy rows [S, K].

    Returns (min, max) of V' - V for the span test.
    """
    n_s, n_k = succ.shape
    lo = np.inf
    hi = -np.inf
    for s in nb.prange(n_s):
        acc = 0.0
        for k in range(n_k):
            acc += prob[s, k] * values[succ[s, k]]
        x = rewards[s] + discount * acc
        v_out[s] = x
        d = x - values[s]
        lo = min(lo, d)
        hi = max(hi, d)
    return lo, hi
