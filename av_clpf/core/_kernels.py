"""Numba kernels for the solvers' hot loops over the [S, A, K] transition layout, and for the
ensemble's ``noisy-or`` likelihood over its occupancy triplets (``ensemble._NoisyOr``).

Determinism: every state's row is computed by one thread with the same
floating-point operations in the same order, and the only cross-state
reductions are min and max (exact in any order), so results are bit-identical
for any thread count and between the serial and parallel build of a kernel.
No ``fastmath``: it would let LLVM reorder the sums.

Most kernels are compiled twice, as ``NAME`` (parallel) and ``NAME_serial``;
small MDPs run serially because a parallel region costs more than their work.
"""

from __future__ import annotations

import types

import numba as nb
import numpy as np


def _bellman(succ, prob, width, rewards, mask, terminal, discount, values, v_out, policy):  # pragma: no cover
    """(T V)(s) = max_a R(s, a) + gamma sum_k p V(succ) and its greedy policy (in place).

    Terminal states get V = 0 and their first valid action. Where rows have a width (K != 3,
    AV), terminal states and masked actions are skipped by a branch: the AV MDPs have 1.1 valid
    actions of 16 per state and 48 % of their states terminal (session 31, the same floats: a
    backup of AV train 7.6 -> 5.1 ms; in a slow phase of the machine 55 -> 12.6 ms). The
    arrays are walked flat. Returns (min, max) of T V - V and the number of states whose
    greedy action differs from ``policy`` on entry. ``width[s, a]`` ends the successor slots
    that can hold probability (``Transitions.width``): the padding after it adds 0 * V,
    nothing, but reading it was most of a backup's memory traffic (AV: 3.2 of 24 slots on
    average). Keep this loop lean: even unexecuted extra work in it (gathering rows) slows it
    down (docs/design.md, "Solvers and the MDP", has the measurements).
    """
    n_s, n_a, n_k = succ.shape
    sf = succ.reshape(-1)
    pf = prob.reshape(-1)
    wf = width.reshape(-1)
    rf = rewards.reshape(-1)
    mf = mask.reshape(-1)
    lo = np.inf
    hi = -np.inf
    changes = 0
    for s in nb.prange(n_s):
        best = -np.inf
        best_a = -1
        j = s * n_a
        live = not terminal[s]
        if n_k == 3:
            # K = 3 (box-pushing, the random benchmark) spelled out: the same sums, faster;
            # spelling out more cases, or a helper function, is slower (docs/design.md). Every
            # pair is computed and a select drops the masked ones (a branch was slower here).
            for a in range(n_a):
                base = (j + a) * n_k
                acc = 0.0
                acc += pf[base] * values[sf[base]]
                acc += pf[base + 1] * values[sf[base + 1]]
                acc += pf[base + 2] * values[sf[base + 2]]
                x = rf[j + a] + discount * acc
                x = x if mf[j + a] else -np.inf
                if x > best:
                    best = x
                    best_a = a
        elif live:  # the width path (AV) skips terminal states and masked actions
            for a in range(n_a):
                if not mf[j + a]:
                    continue
                base = (j + a) * n_k
                acc = 0.0
                for k in range(wf[j + a]):
                    acc += pf[base + k] * values[sf[base + k]]
                x = rf[j + a] + discount * acc
                if x > best:
                    best = x
                    best_a = a
        if best_a < 0 or not live:  # terminal, or every valid Q is -inf / nan
            best_a = 0
            for a in range(n_a):
                if mf[j + a]:
                    best_a = a
                    break
        if not live:
            best = 0.0
        changes += 1 if policy[s] != best_a else 0
        policy[s] = best_a
        v_out[s] = best
        d = best - values[s]
        lo = min(lo, d)
        hi = max(hi, d)
    return lo, hi, changes


def _q_values(succ, prob, width, rewards, mask, terminal, discount, values, q):  # pragma: no cover - compiled
    """Q_V(s, a) = R(s, a) + gamma sum_k p V(succ); -inf on masked actions, 0 on valid terminal ones.

    Same operations in the same order as :func:`_bellman`, so max_a Q_V(s, a) is bit-equal to (T V)(s).
    """
    n_s, n_a, n_k = succ.shape
    sf = succ.reshape(-1)
    pf = prob.reshape(-1)
    for s in nb.prange(n_s):
        live = not terminal[s]
        for a in range(n_a):
            if not mask[s, a]:
                q[s, a] = -np.inf
                continue
            if not live:
                q[s, a] = 0.0
                continue
            base = (s * n_a + a) * n_k
            acc = 0.0
            for k in range(width[s, a]):
                acc += pf[base + k] * values[sf[base + k]]
            q[s, a] = rewards[s, a] + discount * acc


def _myopic(rewards, mask, terminal, v_out, policy):  # pragma: no cover - compiled
    """T V for V = 0, which reads no transitions: (T 0)(s) = max_a R(s, a), and its greedy policy.

    Returns (min, max) of T V - V = T V.
    """
    n_s, n_a = rewards.shape
    lo = np.inf
    hi = -np.inf
    for s in nb.prange(n_s):
        best = -np.inf
        best_a = -1
        for a in range(n_a):
            x = rewards[s, a] if mask[s, a] else -np.inf
            if x > best:
                best = x
                best_a = a
        live = not terminal[s]
        if best_a < 0 or not live:
            best_a = 0
            for a in range(n_a):
                if mask[s, a]:
                    best_a = a
                    break
        if not live:
            best = 0.0
        policy[s] = best_a
        v_out[s] = best
        lo = min(lo, best)
        hi = max(hi, best)
    return lo, hi


def _valid_min(rewards, mask):  # pragma: no cover - compiled
    """min R(s, a) over valid actions (inf if there are none)."""
    n_s, n_a = rewards.shape
    lo = np.inf
    for s in nb.prange(n_s):
        m = np.inf
        for a in range(n_a):
            x = rewards[s, a] if mask[s, a] else np.inf
            m = min(m, x)
        lo = min(lo, m)
    return lo


def _policy_rows(
    succ,
    prob,
    width,
    rewards,
    terminal,
    policy,
    rows_action,
    rows_succ,
    rows_prob,
    rows_width,
    rows_reward,
):  # pragma: no cover - compiled
    """Gather a policy's rows into contiguous [S, K] arrays (terminal rows zeroed).

    Only rows whose ``rows_action`` differs from ``policy`` are gathered (late in
    policy iteration few actions change); ``rows_action`` is updated.
    """
    n_s, _, n_k = succ.shape
    for s in nb.prange(n_s):
        a = policy[s]
        if rows_action[s] == a:
            continue
        rows_action[s] = a
        live = not terminal[s]
        for k in range(n_k):
            rows_succ[s, k] = succ[s, a, k]
            rows_prob[s, k] = prob[s, a, k] if live else 0.0
        rows_width[s] = width[s, a]
        rows_reward[s] = rewards[s, a] if live else 0.0


def _sweep(rows_succ, rows_prob, rows_width, rows_reward, discount, values, v_out):  # pragma: no cover
    """One Jacobi sweep V'(s) = R_pi(s) + gamma sum_k p V(succ); returns (min, max) of V' - V."""
    n_s, n_k = rows_succ.shape
    sf = rows_succ.reshape(-1)
    pf = rows_prob.reshape(-1)
    lo = np.inf
    hi = -np.inf
    for s in nb.prange(n_s):
        base = s * n_k
        acc = 0.0
        if n_k == 3:
            acc += pf[base] * values[sf[base]]
            acc += pf[base + 1] * values[sf[base + 1]]
            acc += pf[base + 2] * values[sf[base + 2]]
        else:
            for k in range(rows_width[s]):
                acc += pf[base + k] * values[sf[base + k]]
        x = rows_reward[s] + discount * acc
        v_out[s] = x
        d = x - values[s]
        lo = min(lo, d)
        hi = max(hi, d)
    return lo, hi


def _reverse_bfs(succ, prob, allowed, sources):  # pragma: no cover - compiled
    """Breadth-first search backwards from ``sources`` along the allowed (s, a) pairs.

    s is reached at rank k + 1 when an allowed action of s has a positive-probability successor
    of rank k (sources have rank 0). Returns (rank, via), int64 [S] each: -1 where s is not
    reached; ``via[s]`` is the first allowed action found that leads one rank down (-1 for
    sources). Predecessors are stored once as a CSR array (counting sort), so the search is
    linear in the number of transitions.
    """
    n_s, n_a, n_k = succ.shape
    start = np.zeros(n_s + 1, np.int64)
    for s in range(n_s):
        for a in range(n_a):
            if allowed[s, a]:
                for k in range(n_k):
                    if prob[s, a, k] > 0.0:
                        start[succ[s, a, k] + 1] += 1
    for s in range(n_s):
        start[s + 1] += start[s]
    fill = start[:-1].copy()
    pred = np.empty(start[n_s], np.int64)
    for s in range(n_s):
        for a in range(n_a):
            if allowed[s, a]:
                for k in range(n_k):
                    if prob[s, a, k] > 0.0:
                        t = succ[s, a, k]
                        pred[fill[t]] = s * n_a + a
                        fill[t] += 1
    rank = np.full(n_s, -1, np.int64)
    via = np.full(n_s, -1, np.int64)
    queue = np.empty(n_s, np.int64)
    head = 0
    tail = 0
    for s in range(n_s):
        if sources[s]:
            rank[s] = 0
            queue[tail] = s
            tail += 1
    while head < tail:
        t = queue[head]
        head += 1
        for j in range(start[t], start[t + 1]):
            s = pred[j] // n_a
            if rank[s] < 0:
                rank[s] = rank[t] + 1
                via[s] = pred[j] % n_a
                queue[tail] = s
                tail += 1
    return rank, via


def _gauss_solve(a, b):  # pragma: no cover - compiled
    """x with a x = b by Gaussian elimination with partial pivoting (the algorithm of LAPACK's
    getrf/getrs, not its floats: division by the pivot, row-wise back substitution, no fused
    multiply-add; results differ from ``np.linalg.solve`` in the last bits), overwriting a and
    b; returns (x, ok), ok False when a pivot is 0 (a is singular).

    Written out rather than ``np.linalg.solve``: numba's LAPACK binding of that one call took
    8 of the 12 s a process spent compiling these kernels from an empty cache."""
    m = len(b)
    x = np.zeros(m)
    for j in range(m):
        p = j
        big = abs(a[j, j])
        for i in range(j + 1, m):
            if abs(a[i, j]) > big:
                big = abs(a[i, j])
                p = i
        if big == 0.0:
            return x, False
        if p != j:
            for k in range(m):
                a[j, k], a[p, k] = a[p, k], a[j, k]
            b[j], b[p] = b[p], b[j]
        for i in range(j + 1, m):
            f = a[i, j] / a[j, j]
            if f != 0.0:
                for k in range(j + 1, m):
                    a[i, k] -= f * a[j, k]
                b[i] -= f * b[j]
    for i in range(m - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, m):
            acc -= a[i, k] * x[k]
        x[i] = acc / a[i, i]
    return x, True


def _chain_values(succ, prob, rewards, policy, fixed, max_block, discount):  # pragma: no cover - compiled
    """V = R_pi + gamma P_pi V for a deterministic policy (proper when gamma = 1), by the strongly
    connected components of its chain.

    Tarjan's algorithm (iterative) closes each component after every component it can reach, so
    the components are solved in that order, each with its successors' values known: a singleton
    in closed form V = (R + gamma sum_{s' != s} p V(s')) / (1 - gamma p(s, s)), a larger one by a
    dense solve.
    States in ``fixed`` (terminal, or not evaluated) have V = 0 and no rows. Returns (V, ok);
    ok is False when a component is larger than ``max_block`` (the caller solves another way) or
    has no way out while undiscounted (the policy is not proper there).
    """
    n_s, _, n_k = succ.shape
    values = np.zeros(n_s)
    index = np.full(n_s, -1, np.int64)
    low = np.zeros(n_s, np.int64)
    on_stack = np.zeros(n_s, np.bool_)
    stack = np.empty(n_s, np.int64)
    call = np.empty(n_s, np.int64)
    edge = np.empty(n_s, np.int64)
    pos = np.full(n_s, -1, np.int64)
    top = 0
    counter = 0
    for root in range(n_s):
        if fixed[root] or index[root] >= 0:
            continue
        depth = 0
        call[0] = root
        edge[0] = 0
        index[root] = low[root] = counter
        counter += 1
        stack[top] = root
        top += 1
        on_stack[root] = True
        while depth >= 0:
            v = call[depth]
            if edge[depth] < n_k:
                k = edge[depth]
                edge[depth] += 1
                w = succ[v, policy[v], k]
                if prob[v, policy[v], k] <= 0.0 or fixed[w]:
                    continue
                if index[w] < 0:
                    index[w] = low[w] = counter
                    counter += 1
                    stack[top] = w
                    top += 1
                    on_stack[w] = True
                    depth += 1
                    call[depth] = w
                    edge[depth] = 0
                elif on_stack[w]:
                    low[v] = min(low[v], index[w])
                continue
            if low[v] == index[v]:
                # v roots a component: stack[first:top]; everything it reaches outside is done.
                first = top - 1
                while stack[first] != v:
                    first -= 1
                m = top - first
                if m == 1:
                    # The leak sum_{s' != s} p, not 1 - p(s, s): exact when p(s, s) is near 1.
                    # undiscounted: the sum from R on, as before the discount was added (same floats)
                    acc = rewards[v, policy[v]] if discount == 1.0 else 0.0
                    leak = 0.0
                    stay = 0.0
                    for k in range(n_k):
                        w = succ[v, policy[v], k]
                        p = prob[v, policy[v], k]
                        if p > 0.0 and w != v:
                            leak += p
                            if not fixed[w]:
                                acc += p * values[w]
                        elif p > 0.0:
                            stay += p
                    if discount == 1.0:
                        if leak <= 0.0:
                            return values, False
                        values[v] = acc / leak
                    else:
                        values[v] = (rewards[v, policy[v]] + discount * acc) / (1.0 - discount * stay)
                else:
                    if m > max_block:
                        return values, False
                    for i in range(m):
                        pos[stack[first + i]] = i
                    a = np.eye(m)
                    b = np.empty(m)
                    leaks = False
                    for i in range(m):
                        u = stack[first + i]
                        acc = rewards[u, policy[u]] if discount == 1.0 else 0.0
                        for k in range(n_k):
                            w = succ[u, policy[u], k]
                            p = prob[u, policy[u], k]
                            if p <= 0.0:
                                continue
                            if pos[w] >= 0:
                                a[i, pos[w]] -= discount * p
                            else:
                                leaks = True
                                if not fixed[w]:
                                    acc += p * values[w]
                        b[i] = acc if discount == 1.0 else rewards[u, policy[u]] + discount * acc
                    for i in range(m):
                        pos[stack[first + i]] = -1
                    if not leaks and discount == 1.0:  # a closed class without the goal: I - P is singular
                        return values, False
                    x, solved = _gauss_solve_serial(a, b)
                    if not solved:
                        return values, False
                    for i in range(m):
                        values[stack[first + i]] = x[i]
                for i in range(first, top):
                    on_stack[stack[i]] = False
                top = first
            depth -= 1
            if depth >= 0:
                parent = call[depth]
                low[parent] = min(low[parent], low[v])
    for s in range(n_s):
        if not fixed[s] and not np.isfinite(values[s]):
            return values, False
    return values, True


NOISY_OR_CLAMP = np.float32(1.0 - 1e-7)
"""q = 1 - exp(-beta W) is clamped at this float32 number in the ``noisy-or`` likelihood (a
factor 1 - c q >= 1e-7 of P(f = 0)); q above it has no gradient, q equal to it has one."""


def _scaled_weights(weight, ends, beta, out):  # pragma: no cover - compiled
    """out[t] = -beta_k W_t for member k's triplets ends[k]:ends[k + 1] (float32, as torch).

    Loops index views from 0 (here and in :func:`_noisy_or_terms`): a loop from ends[k] to
    ends[k + 1] over the whole arrays ran 4-18x slower (LLVM did not vectorise it)."""
    for k in range(len(ends) - 1):
        b = beta[k]
        start = ends[k]
        w, o = weight[start:], out[start:]
        for i in range(ends[k + 1] - start):
            o[i] = -b * w[i]


def _noisy_or_terms(indptr, column, weight, c, q, neg_cq, cv):  # pragma: no cover - compiled
    """Per triplet t of row r (CSR ``indptr``, ``column``): neg_cq[t] = -c[column t] min(q_t,
    NOISY_OR_CLAMP) (float32, as torch); per row cv[r] = sum_t W_t c[column t] (eq. 8, summed in
    float64)."""
    for r in range(len(indptr) - 1):
        start = indptr[r]
        col, w, qr, o = column[start:], weight[start:], q[start:], neg_cq[start:]
        acc = 0.0
        for i in range(indptr[r + 1] - start):
            ct = c[col[i]]
            o[i] = -ct * min(qr[i], NOISY_OR_CLAMP)
            acc += np.float64(w[i]) * ct
        cv[r] = acc


def _row_sums(indptr, x, out):  # pragma: no cover - compiled
    """out[r] = sum of x over row r's triplets (summed in float64)."""
    for r in range(len(indptr) - 1):
        acc = 0.0
        for t in range(indptr[r], indptr[r + 1]):
            acc += x[t]
        out[r] = acc


def _noisy_or_grad(
    indptr, column, weight, rows, c, q, neg_cq, grad_p0, grad_cv, d_c, d_beta
):  # pragma: no cover
    """The ``noisy-or`` likelihood's and CV's gradients in one pass over the triplets (float64
    sums): with g = dL/d log P(f = 0 | row) / (1 - c q), dL/dc[u] += -g q + dL/dCV(row) W_t and
    dL/dbeta_k += -g c W (1 - q) where q <= NOISY_OR_CLAMP (clamped q has no gradient); row r
    belongs to member r // rows. ``d_c`` and ``d_beta`` are zeroed here."""
    d_c[:] = 0.0
    d_beta[:] = 0.0
    for r in range(len(indptr) - 1):
        gl = np.float64(grad_p0[r])
        gv = np.float64(grad_cv[r])
        db = 0.0
        for t in range(indptr[r], indptr[r + 1]):
            u = column[t]
            qt = np.float64(min(q[t], NOISY_OR_CLAMP))
            wt = np.float64(weight[t])
            g = gl / (1.0 + np.float64(neg_cq[t]))
            d_c[u] += gv * wt - g * qt
            if q[t] <= NOISY_OR_CLAMP:
                db -= g * np.float64(c[u]) * wt * (1.0 - qt)
        d_beta[r // rows] += db


def _compile(fn: types.FunctionType, parallel: bool) -> nb.core.registry.CPUDispatcher:
    """njit ``fn`` under a name of its own per variant.

    numba's on-disk cache keys entries by function name and line, not by the
    ``parallel`` flag, so two builds of one function would share (and clobber)
    one cache entry; a renamed copy gets its own.
    """
    suffix = "_parallel" if parallel else "_serial"
    clone = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + suffix, fn.__defaults__)
    clone.__qualname__ = fn.__qualname__ + suffix
    return nb.njit(parallel=parallel, cache=True)(clone)


bellman = _compile(_bellman, parallel=True)
bellman_serial = _compile(_bellman, parallel=False)
q_values = _compile(_q_values, parallel=True)
q_values_serial = _compile(_q_values, parallel=False)
myopic = _compile(_myopic, parallel=True)
myopic_serial = _compile(_myopic, parallel=False)
valid_min = _compile(_valid_min, parallel=False)
policy_rows = _compile(_policy_rows, parallel=True)
policy_rows_serial = _compile(_policy_rows, parallel=False)
sweep = _compile(_sweep, parallel=True)
sweep_serial = _compile(_sweep, parallel=False)
reverse_bfs = _compile(_reverse_bfs, parallel=False)
_gauss_solve_serial = _compile(_gauss_solve, parallel=False)
chain_values = _compile(_chain_values, parallel=False)
scaled_weights = _compile(_scaled_weights, parallel=False)
noisy_or_terms = _compile(_noisy_or_terms, parallel=False)
row_sums = _compile(_row_sums, parallel=False)
noisy_or_grad = _compile(_noisy_or_grad, parallel=False)
