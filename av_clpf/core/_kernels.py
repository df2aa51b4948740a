"""Numba kernels for the solvers' hot loops over the [S, A, K] transition layout.

Determinism: every state's row is computed by one thread with the same
floating-point operations in the same order, and the only cross-state
reductions are min/max (per fixed chunk, then over chunks), so results are
bit-identical for any thread count and between the serial and parallel builds
of a kernel. No ``fastmath``: it would let LLVM reorder the sums.

Each kernel is compiled twice, as ``NAME`` (parallel) and ``NAME_serial``:
small MDPs (and single sweeps, which are too short to amortize a parallel
region) run serially.
"""

from __future__ import annotations

import types

import numba as nb
import numpy as np

CHUNKS = 64
"""Fixed number of row blocks for the min/max reductions (independent of the thread count)."""


def _bellman(
    succ, prob, rewards, mask, terminal, discount, values, v_out, policy,
    rows_succ, rows_prob, rows_reward, write_rows, q, write_q,
):  # pragma: no cover - compiled
    """(T V)(s) = max_a R(s, a) + gamma sum_k p V(succ) with its greedy policy.

    Fused extras: the greedy policy's rows (``write_rows``, for evaluation
    sweeps) and Q itself (``write_q``); terminal states get V = 0, zero rows
    and Q = 0 on their valid actions. Masked actions are excluded with a select
    rather than a branch (a branch costs about 1.5x here). Returns
    (min, max) of T V - V.
    """
    n_s, n_a, n_k = succ.shape
    step = (n_s + CHUNKS - 1) // CHUNKS
    los = np.empty(CHUNKS)
    his = np.empty(CHUNKS)
    for c in nb.prange(CHUNKS):
        lo = np.inf
        hi = -np.inf
        for s in range(c * step, min(n_s, (c + 1) * step)):
            live = not terminal[s]
            best = -np.inf
            best_a = -1
            for a in range(n_a):
                acc = 0.0
                for k in range(n_k):
                    acc += prob[s, a, k] * values[succ[s, a, k]]
                x = rewards[s, a] + discount * acc
                x = x if mask[s, a] else -np.inf
                if write_q:
                    q[s, a] = x if live else (0.0 if mask[s, a] else -np.inf)
                if x > best or (best_a < 0 and mask[s, a]):
                    best = x
                    best_a = a
            if not live:
                best = 0.0
                best_a = -1
                for a in range(n_a):
                    if mask[s, a]:
                        best_a = a
                        break
            if best_a < 0:  # no valid action (only terminal states may lack one)
                best_a = 0
            policy[s] = best_a
            v_out[s] = best
            d = best - values[s]
            lo = min(lo, d)
            hi = max(hi, d)
            if write_rows:
                for k in range(n_k):
                    rows_succ[s, k] = succ[s, best_a, k]
                    rows_prob[s, k] = prob[s, best_a, k] if live else 0.0
                rows_reward[s] = rewards[s, best_a] if live else 0.0
        los[c] = lo
        his[c] = hi
    return los.min(), his.max()


def _myopic(
    succ, prob, rewards, mask, terminal, v_out, policy, rows_succ, rows_prob, rows_reward,
):  # pragma: no cover - compiled
    """T V for V = 0, which needs no transitions: max_a R(s, a) (rows sum to one).

    Also gathers the greedy (myopic) policy's rows; returns (min, max) of T V - V = T V.
    """
    n_s, n_a, n_k = succ.shape
    step = (n_s + CHUNKS - 1) // CHUNKS
    los = np.empty(CHUNKS)
    his = np.empty(CHUNKS)
    for c in nb.prange(CHUNKS):
        lo = np.inf
        hi = -np.inf
        for s in range(c * step, min(n_s, (c + 1) * step)):
            live = not terminal[s]
            best = -np.inf
            best_a = -1
            for a in range(n_a):
                x = rewards[s, a] if mask[s, a] else -np.inf
                if x > best or (best_a < 0 and mask[s, a]):
                    best = x
                    best_a = a
            if not live:
                best = 0.0
                best_a = -1
                for a in range(n_a):
                    if mask[s, a]:
                        best_a = a
                        break
            if best_a < 0:
                best_a = 0
            policy[s] = best_a
            v_out[s] = best
            lo = min(lo, best)
            hi = max(hi, best)
            for k in range(n_k):
                rows_succ[s, k] = succ[s, best_a, k]
                rows_prob[s, k] = prob[s, best_a, k] if live else 0.0
            rows_reward[s] = rewards[s, best_a] if live else 0.0
        los[c] = lo
        his[c] = hi
    return los.min(), his.max()


def _policy_rows(
    succ, prob, rewards, terminal, policy, rows_succ, rows_prob, rows_reward,
):  # pragma: no cover - compiled
    """Gather a policy's rows into contiguous [S, K] arrays; terminal rows are zeroed."""
    n_s, _, n_k = succ.shape
    for s in nb.prange(n_s):
        a = policy[s]
        live = not terminal[s]
        for k in range(n_k):
            rows_succ[s, k] = succ[s, a, k]
            rows_prob[s, k] = prob[s, a, k] if live else 0.0
        rows_reward[s] = rewards[s, a] if live else 0.0


def _sweep(rows_succ, rows_prob, rows_reward, discount, values, v_out):  # pragma: no cover - compiled
    """One Jacobi sweep V'(s) = R_pi(s) + gamma sum_k p V(succ); returns (min, max) of V' - V."""
    n_s, n_k = rows_succ.shape
    step = (n_s + CHUNKS - 1) // CHUNKS
    los = np.empty(CHUNKS)
    his = np.empty(CHUNKS)
    for c in nb.prange(CHUNKS):
        lo = np.inf
        hi = -np.inf
        for s in range(c * step, min(n_s, (c + 1) * step)):
            acc = 0.0
            for k in range(n_k):
                acc += rows_prob[s, k] * values[rows_succ[s, k]]
            x = rows_reward[s] + discount * acc
            v_out[s] = x
            d = x - values[s]
            lo = min(lo, d)
            hi = max(hi, d)
        los[c] = lo
        his[c] = hi
    return los.min(), his.max()


def _evaluate(
    rows_succ, rows_prob, rows_reward, discount, values, work, threshold, max_sweeps,
):  # pragma: no cover - compiled
    """Jacobi sweeps on policy rows until span(V' - V) <= threshold or ``max_sweeps``.

    ``values`` holds the result on return; ``work`` is scratch of the same size.
    Returns (sweeps, min, max) of the last sweep's V' - V.
    """
    n_s, n_k = rows_succ.shape
    step = (n_s + CHUNKS - 1) // CHUNKS
    los = np.empty(CHUNKS)
    his = np.empty(CHUNKS)
    lo = -np.inf
    hi = np.inf
    n = 0
    while n < max_sweeps:
        src = values if n % 2 == 0 else work
        dst = work if n % 2 == 0 else values
        for c in nb.prange(CHUNKS):
            clo = np.inf
            chi = -np.inf
            for s in range(c * step, min(n_s, (c + 1) * step)):
                acc = 0.0
                for k in range(n_k):
                    acc += rows_prob[s, k] * src[rows_succ[s, k]]
                x = rows_reward[s] + discount * acc
                dst[s] = x
                d = x - src[s]
                clo = min(clo, d)
                chi = max(chi, d)
            los[c] = clo
            his[c] = chi
        lo = los.min()
        hi = his.max()
        n += 1
        if hi - lo <= threshold:
            break
    if n % 2 == 1:
        values[:] = work
    return n, lo, hi


def _compile(fn, parallel: bool):
    """njit ``fn`` under a name of its own per variant.

    numba's on-disk cache keys entries by function name and line, not by the
    ``parallel`` flag, so two builds of one function would share (and clobber)
    a cache entry; a renamed copy gets its own.
    """
    suffix = "_parallel" if parallel else "_serial"
    clone = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + suffix, fn.__defaults__, fn.__closure__)
    clone.__qualname__ = fn.__qualname__ + suffix
    return nb.njit(parallel=parallel, cache=True)(clone)


bellman = _compile(_bellman, parallel=True)
bellman_serial = _compile(_bellman, parallel=False)
myopic = _compile(_myopic, parallel=True)
myopic_serial = _compile(_myopic, parallel=False)
policy_rows = _compile(_policy_rows, parallel=True)
policy_rows_serial = _compile(_policy_rows, parallel=False)
sweep = _compile(_sweep, parallel=True)
_sweep_serial = _compile(_sweep, parallel=False)
evaluate = _compile(_evaluate, parallel=True)
evaluate_serial = _compile(_evaluate, parallel=False)
