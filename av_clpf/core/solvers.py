"""Solvers over :class:`~av_clpf.core.mdp.TabularMDP`: pure functions returning frozen results.

* :func:`value_iteration` and :func:`modified_policy_iteration` (the fast default),
* :func:`policy_evaluation` for a fixed deterministic policy,
* :func:`scalarize` for the linear-scalarized MOMDP of Section III,
* :func:`lexicographic` for the lexicographic MDP with slack (Section III):
  A_{i+1}(s) = {a in A_i(s) : max_a' Q_i(s, a') - Q_i(s, a) <= delta_i}.

Stopping rule (Puterman, Thm. 6.6.6): for any V, with d = T V - V,
T V + g min(d) <= V* <= T V + g max(d), g = gamma / (1 - gamma). Solvers stop once
g * span(d) / 2 <= tol and return the midpoint of those bounds, so
||V - V*||_inf <= tol. Terminal states keep V = 0 exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from av_clpf.core import _kernels
from av_clpf.core.mdp import TabularMDP

_NEG = -np.inf


@dataclass(frozen=True)
class Solution:
    """Result of a solver."""

    values: np.ndarray
    """V(s), float64 [S]."""
    q: np.ndarray
    """Q(s, a), float64 [S, A]; -inf on masked actions."""
    policy: np.ndarray
    """Greedy deterministic policy, int64 [S]."""
    iterations: int
    """Bellman backups performed."""


class _Workspace:
    """Contiguous views of the MDP and buffers reused across iterations."""

    def __init__(self, mdp: TabularMDP) -> None:
        t = mdp.transitions
        self.mdp = mdp
        self.succ = t.successors
        self.prob = t.probabilities
        self.rewards = np.ascontiguousarray(mdp.rewards, dtype=np.float64)
        self.mask = np.ascontiguousarray(mdp.action_mask)
        self.terminal = np.ascontiguousarray(mdp.terminal)
        self.q = np.empty((mdp.num_states, mdp.num_actions))
        self.policy = np.empty(mdp.num_states, dtype=np.int64)

    def backup(self, values: np.ndarray, write_q: bool = False) -> np.ndarray:
        out = np.empty_like(values)
        _kernels.bellman_backup(
            self.succ, self.prob, self.rewards, self.mask, self.terminal,
            self.mdp.discount, values, self.q, write_q, self.policy, out,
        )
        return out

    def policy_rows(self, policy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Contiguous successor, probability and reward rows of a policy (terminals zeroed)."""
        n, k = self.mdp.num_states, self.succ.shape[2]
        rows = (np.empty((n, k), np.int32), np.empty((n, k)), np.empty(n))
        _kernels.policy_rows(self.succ, self.prob, self.rewards, self.terminal, policy, *rows)
        return rows

    def sweep(self, rows: tuple[np.ndarray, np.ndarray, np.ndarray], values: np.ndarray) -> tuple[np.ndarray, float]:
        """One evaluation sweep; returns the new values and the span of the change."""
        out = np.empty_like(values)
        lo, hi = _kernels.policy_sweep(rows[0], rows[1], rows[2], self.mdp.discount, values, out)
        return out, lo, hi


def _finish(ws: _Workspace, values: np.ndarray, backups: int) -> Solution:
    """Q of the returned values, and its greedy policy (one extra backup)."""
    ws.backup(values, write_q=True)
    return Solution(values, ws.q, ws.policy.copy(), backups)


def _converged(mdp: TabularMDP, v_new: np.ndarray, v_old: np.ndarray, tol: float) -> tuple[bool, np.ndarray]:
    """Span test of the MacQueen bounds; on success also return the corrected values."""
    d = v_new - v_old
    lo, hi = d.min(), d.max()
    g = mdp.discount / (1.0 - mdp.discount)
    if g * (hi - lo) / 2.0 > tol:
        return False, v_new
    v = v_new + g * (hi + lo) / 2.0
    if mdp.has_terminal:
        v[mdp.terminal] = 0.0
    return True, v


def _initial_values(mdp: TabularMDP) -> np.ndarray:
    # A lower bound on V*: with it, modified policy iteration is monotone.
    r = np.where(mdp.action_mask, mdp.rewards, np.inf).min()
    v = np.full(mdp.num_states, min(r, 0.0) / (1.0 - mdp.discount))
    v[mdp.terminal] = 0.0
    return v


def value_iteration(
    mdp: TabularMDP,
    tol: float = 1e-6,
    max_iterations: int = 100_000,
    initial_values: np.ndarray | None = None,
) -> Solution:
    """Standard value iteration (Jacobi updates)."""
    v = _initial_values(mdp) if initial_values is None else np.array(initial_values, dtype=np.float64)
    ws = _Workspace(mdp)
    for it in range(1, max_iterations + 1):
        v_new = ws.backup(v)
        done, v_out = _converged(mdp, v_new, v, tol)
        v = v_new
        if done:
            break
    else:
        v_out = v
    return _finish(ws, v_out, it)


def modified_policy_iteration(
    mdp: TabularMDP,
    tol: float = 1e-6,
    evaluation_sweeps: int = 50,
    max_iterations: int = 100_000,
    initial_values: np.ndarray | None = None,
) -> Solution:
    """Modified policy iteration (Puterman 6.5): greedy step, then ``evaluation_sweeps``
    partial evaluation sweeps V <- R_pi + gamma P_pi V on the sparse policy matrix."""
    v = _initial_values(mdp) if initial_values is None else np.array(initial_values, dtype=np.float64)
    ws = _Workspace(mdp)
    backups = 0
    v_out = v
    for _ in range(max_iterations):
        v_new = ws.backup(v)
        backups += 1
        done, v_out = _converged(mdp, v_new, v, tol)
        if done:
            break
        rows = ws.policy_rows(ws.policy)
        v = v_new
        g = mdp.discount / (1.0 - mdp.discount)
        for _ in range(evaluation_sweeps):
            v, lo, hi = ws.sweep(rows, v)
            if g * (hi - lo) / 2.0 <= tol:
                break
    return _finish(ws, v_out, backups)


def policy_evaluation(
    mdp: TabularMDP,
    policy: np.ndarray,
    rewards: np.ndarray | None = None,
    tol: float = 1e-8,
    max_iterations: int = 1_000_000,
) -> np.ndarray:
    """V^pi for a deterministic policy, by iterating V <- R_pi + gamma P_pi V.

    ``rewards`` overrides the MDP's reward (e.g. to evaluate a constraint objective).
    """
    m = mdp if rewards is None else mdp.with_rewards(rewards)
    ws = _Workspace(m)
    rows = ws.policy_rows(np.asarray(policy, dtype=np.int64))
    v = np.zeros(m.num_states)
    g = m.discount / (1.0 - m.discount)
    for _ in range(max_iterations):
        v_next, lo, hi = ws.sweep(rows, v)
        if g * (hi - lo) / 2.0 <= tol:
            return v_next + g * (hi + lo) / 2.0 * (~m.terminal)
        v = v_next
    return v


def solve(mdp: TabularMDP, tol: float = 1e-6, method: str = "mpi") -> Solution:
    """Solve with the named method: ``mpi`` (default) or ``vi``."""
    if method == "mpi":
        return modified_policy_iteration(mdp, tol=tol)
    if method == "vi":
        return value_iteration(mdp, tol=tol)
    raise ValueError(f"unknown solver method {method!r} (expected 'mpi' or 'vi')")


def scalarize(rewards: Sequence[np.ndarray], weights: Sequence[float]) -> np.ndarray:
    """Linear scalarization f_w(R) = w^T R of a MOMDP's reward vector (Section III)."""
    if len(rewards) != len(weights):
        raise ValueError("one weight per objective")
    out = np.zeros_like(np.asarray(rewards[0], dtype=np.float64))
    for r, w in zip(rewards, weights, strict=True):
        if w:
            out = out + float(w) * np.asarray(r, dtype=np.float64)
    return out


@dataclass(frozen=True)
class LexSolution:
    """Result of :func:`lexicographic`: one :class:`Solution` per objective."""

    solutions: tuple[Solution, ...]
    """Per objective, in lexicographic order, each over its restricted action set."""
    action_masks: tuple[np.ndarray, ...]
    """A_i(s) used for objective i."""

    @property
    def policy(self) -> np.ndarray:
        return self.solutions[-1].policy


def lexicographic(
    mdp: TabularMDP,
    rewards: Sequence[np.ndarray],
    slack: Sequence[float],
    tol: float = 1e-6,
    method: str = "mpi",
) -> LexSolution:
    """Solve the LMDP <S, A, T, [R_1..R_k], Delta, o> in order (Section III).

    After objective i, actions are kept where max_a' Q_i(s, a') - Q_i(s, a) <= delta_i
    (plus a solver-tolerance margin, so slack 0 keeps exact ties).
    """
    if len(slack) != len(rewards) - 1:
        raise ValueError("lexicographic needs one slack per objective but the last")
    if any(d < 0 for d in slack):
        raise ValueError("slack must be non-negative")
    mask = mdp.action_mask.copy()
    sols, masks = [], []
    for i, r in enumerate(rewards):
        sol = solve(mdp.with_rewards(r).with_action_mask(mask), tol=tol, method=method)
        sols.append(sol)
        masks.append(mask)
        if i < len(slack):
            margin = slack[i] + 2.0 * tol
            keep = sol.q >= sol.values[:, None] - margin
            mask = mask & keep
            mask[mdp.terminal] = mdp.action_mask[mdp.terminal]
    return LexSolution(tuple(sols), tuple(masks))
