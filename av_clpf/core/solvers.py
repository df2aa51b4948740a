"""Solvers over :class:`~av_clpf.core.mdp.TabularMDP`: pure functions returning frozen results.

* :func:`modified_policy_iteration` (the fast default), :func:`policy_iteration` and
  :func:`value_iteration`,
* :func:`policy_evaluation` for a fixed deterministic policy,
* :func:`scalarize` for the linear-scalarized MOMDP of Section III,
* :func:`lexicographic` for the lexicographic MDP with slack (Section III):
  A_{i+1}(s) = {a in A_i(s) : max_a' Q_i(s, a') - Q_i(s, a) <= delta_i},
* the goal-reaching (stochastic shortest path, SSP) counterparts, undiscounted and over
  *proper* policies only (those that reach a terminal state with probability 1):
  :func:`goal_reach` (where that is possible, and one such policy),
  :func:`ssp_policy_evaluation`, :func:`ssp_policy_iteration` and :func:`lexicographic_ssp`.

Stopping rule (Puterman, Thm. 6.6.6): for any V, with d = T V - V,
T V + g min(d) <= V* <= T V + g max(d), g = gamma / (1 - gamma). Solvers stop once
g * span(d) / 2 <= tol and return the midpoint of those bounds, so
||V - V*||_inf <= tol. The same bounds give Q* = R + gamma P V* within tol of
Q_V + g (min(d) + max(d)) / 2, which is the ``q`` returned, so ``values`` is
exactly its row maximum and ``policy`` its argmax. Terminal states keep V = 0 exactly.

Speed: a Bellman backup streams all of T (45 bytes per (s, a) with K = 3), so
modified policy iteration does few of them (about as few as policy iteration)
and evaluates each greedy policy with cheap Jacobi sweeps over its contiguous
[S, K] rows (re-gathered only where the action changed), stopping once the
sweep span falls below a fraction of the last backup's span that shrinks as
the policy settles. From V = 0 the first backup reads only the rewards. Q is
only materialized when ``Solution.q`` is first read.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import MatrixRankWarning, spsolve

from av_clpf.core import _kernels
from av_clpf.core.mdp import TabularMDP

PARALLEL_MIN_ENTRIES = 1 << 17
"""Backups run multi-threaded when S * A * K reaches this (below it a parallel region costs more)."""
PARALLEL_SWEEP_MIN_ENTRIES = 1 << 20
"""Evaluation sweeps run multi-threaded when S * K reaches this."""
CHAIN_BLOCK = 256
"""Largest strongly connected component of a policy's chain solved densely (the SSP solvers'
evaluations, ``modified_policy_iteration(evaluation="chain")``); a larger one sends the SSP
evaluation to sparse LU, and the chain evaluation of that solve to Jacobi sweeps [states]."""


def _parallel(entries: int, threshold: int) -> bool:
    """Use a kernel's parallel build: the work is large enough and numba has more than one thread.

    With one thread (a pool worker) the serial build does the same (bit-identical) work without a
    parallel region, and the slow-to-compile parallel builds are never compiled.
    """
    return entries >= threshold and numba.get_num_threads() > 1


@dataclass(frozen=True, eq=False)
class Solution:
    """Result of a solver."""

    values: np.ndarray
    """V(s), float64 [S]."""
    _q: np.ndarray | Callable[[], np.ndarray] = field(repr=False)
    """Q(s, a), or a function computing it on first access (see :attr:`q`)."""
    policy: np.ndarray
    """Greedy deterministic policy, int64 [S]."""
    iterations: int
    """Bellman backups performed (full greedy steps over all actions)."""

    @property
    def q(self) -> np.ndarray:
        """Q(s, a), float64 [S, A]; -inf on masked actions, 0 on valid actions of terminal states.

        Computed (one more backup) on first access: most callers only need the policy.
        """
        if callable(self._q):
            object.__setattr__(self, "_q", self._q())
        return self._q


class _Workspace:
    """Contiguous views of the MDP, the kernels to use, and reusable buffers."""

    def __init__(
        self, mdp: TabularMDP, rewards: np.ndarray | None = None, parallel: bool | None = None
    ) -> None:
        t = mdp.transitions
        n, a, k = t.successors.shape
        self.mdp = mdp
        self.discount = float(mdp.discount)
        self.succ = t.successors
        self.prob = t.probabilities
        self.width = t.width
        self.rewards = np.ascontiguousarray(mdp.rewards if rewards is None else rewards, dtype=np.float64)
        if self.rewards.shape != (n, a):
            raise ValueError(f"rewards must have shape {(n, a)}, got {self.rewards.shape}")
        self.mask = np.ascontiguousarray(mdp.action_mask, dtype=np.bool_)
        self.terminal = np.ascontiguousarray(mdp.terminal, dtype=np.bool_)
        par_backup = _parallel(n * a * k, PARALLEL_MIN_ENTRIES) if parallel is None else parallel
        par_sweep = _parallel(n * k, PARALLEL_SWEEP_MIN_ENTRIES) if parallel is None else parallel
        self._bellman = _kernels.bellman if par_backup else _kernels.bellman_serial
        self._myopic = _kernels.myopic if par_backup else _kernels.myopic_serial
        self._q_values = _kernels.q_values if par_backup else _kernels.q_values_serial
        self._policy_rows = _kernels.policy_rows if par_backup else _kernels.policy_rows_serial
        self._sweep = _kernels.sweep if par_sweep else _kernels.sweep_serial
        self.policy = np.empty(n, dtype=np.int64)
        self.rows = (np.empty((n, k), np.int32), np.empty((n, k)), np.empty(n, np.int32), np.empty(n))
        self.rows_action = np.full(n, -1, dtype=np.int64)
        self.work = np.empty(n)

    def backup(self, values: np.ndarray, out: np.ndarray, rows: bool = False) -> tuple[float, float, int]:
        """out = T values, greedy policy (and its rows); returns (min, max) of out - values, #changed."""
        lo, hi, changes = self._bellman(
            self.succ,
            self.prob,
            self.width,
            self.rewards,
            self.mask,
            self.terminal,
            self.discount,
            values,
            out,
            self.policy,
        )
        if rows:
            self.policy_rows(self.policy)
        return lo, hi, changes

    def myopic(self, out: np.ndarray) -> tuple[float, float]:
        """out = T 0 (no transition reads), greedy policy and its rows."""
        lo, hi = self._myopic(self.rewards, self.mask, self.terminal, out, self.policy)
        self.policy_rows(self.policy)
        return lo, hi

    def valid_min(self) -> float:
        """min R(s, a) over valid actions."""
        return float(_kernels.valid_min(self.rewards, self.mask))

    def policy_rows(self, policy: np.ndarray) -> None:
        """Make ``rows`` those of ``policy`` (re-gathering only the rows whose action changed)."""
        self._policy_rows(
            self.succ,
            self.prob,
            self.width,
            self.rewards,
            self.terminal,
            policy,
            self.rows_action,
            *self.rows,
        )

    def evaluate(self, values: np.ndarray, threshold: float, max_sweeps: int) -> tuple[int, float, float]:
        """Jacobi sweeps on the current rows, in place; returns (sweeps, min, max) of the last change."""
        # A loop in numba around the sweeps measured no faster (and compiles slowly).
        src, dst = values, self.work
        n, lo, hi = 0, -np.inf, np.inf
        while n < max_sweeps:
            lo, hi = self._sweep(*self.rows, self.discount, src, dst)
            n += 1
            src, dst = dst, src
            if hi - lo <= threshold:
                break
        if src is not values:
            values[:] = src
        return n, lo, hi

    def evaluate_chain(self, values: np.ndarray) -> bool:
        """values = V^pi of the current greedy policy, exactly, component by component of its
        chain (:func:`~av_clpf.core._kernels.chain_values`); False, values untouched, when a
        component is larger than ``CHAIN_BLOCK``."""
        v, ok = _kernels.chain_values(
            self.succ, self.prob, self.rewards, self.policy, self.terminal, CHAIN_BLOCK, self.discount
        )
        if ok:
            values[:] = v
        return ok

    def release(self) -> None:
        """Drop the evaluation buffers (a lazy ``Solution.q`` keeps this workspace alive)."""
        self.rows = self.rows_action = self.work = None

    def q_of(self, values: np.ndarray, shift: float) -> np.ndarray:
        """Q_V(s, a) + shift on the valid actions of non-terminal states (fresh buffers)."""
        q = np.empty(self.rewards.shape)
        self._q_values(
            self.succ, self.prob, self.width, self.rewards, self.mask, self.terminal, self.discount, values, q
        )
        if shift:
            live = ~self.terminal
            q[live] += shift  # -inf stays -inf
        return q


def _g(mdp: TabularMDP) -> float:
    return mdp.discount / (1.0 - mdp.discount)


def _solution(
    ws: _Workspace, v_in: np.ndarray, tv: np.ndarray, lo: float, hi: float, backups: int, converged: bool
) -> Solution:
    """Values, lazy Q and policy from the last backup tv = T v_in (MacQueen midpoint when converged)."""
    shift = _g(ws.mdp) * (hi + lo) / 2.0 if converged else 0.0
    values = tv.copy()
    if shift:
        values[~ws.terminal] += shift
    ws.release()
    return Solution(values, lambda: ws.q_of(v_in, shift), ws.policy.copy(), backups)


def _initial_values(ws: _Workspace) -> np.ndarray:
    # A lower bound on V*: from it, modified policy iteration increases monotonically.
    r = ws.valid_min()
    v = np.full(ws.mdp.num_states, min(r, 0.0) / (1.0 - ws.mdp.discount))
    v[ws.terminal] = 0.0
    return v


def _start(ws: _Workspace, initial_values: np.ndarray | None) -> np.ndarray:
    mdp = ws.mdp
    if initial_values is None:
        return _initial_values(ws)
    v = np.array(initial_values, dtype=np.float64)
    if v.shape != (mdp.num_states,):
        raise ValueError(f"initial_values must have shape {(mdp.num_states,)}, got {v.shape}")
    return v


def value_iteration(
    mdp: TabularMDP,
    tol: float = 1e-6,
    max_iterations: int = 100_000,
    initial_values: np.ndarray | None = None,
    *,
    parallel: bool | None = None,
) -> Solution:
    """Plain value iteration V <- T V (Jacobi updates) with the span stopping rule.

    Args:
        mdp: The MDP.
        tol: Bound on ||V - V*||_inf for the returned values.
        max_iterations: Backups before giving up (the last iterate is returned uncorrected).
        initial_values: Start V_0 [S]; default a lower bound on V*.
        parallel: Force multi-threaded (True) or serial (False) kernels; default by size.
    """
    ws = _Workspace(mdp, parallel=parallel)
    g = _g(mdp)
    v = _start(ws, initial_values)
    out = np.empty_like(v)
    for it in range(1, max_iterations + 1):
        lo, hi, _ = ws.backup(v, out)
        if g * (hi - lo) / 2.0 <= tol or it == max_iterations:
            return _solution(ws, v, out, lo, hi, it, g * (hi - lo) / 2.0 <= tol)
        v, out = out, v
    raise ValueError("max_iterations must be at least 1")


def modified_policy_iteration(
    mdp: TabularMDP,
    tol: float = 1e-6,
    evaluation_sweeps: int = 100,
    max_iterations: int = 100_000,
    initial_values: np.ndarray | None = None,
    *,
    sweep_ratio: float = 0.1,
    settled_fraction: float = 0.03,
    evaluation: str = "sweeps",
    parallel: bool | None = None,
) -> Solution:
    """Modified policy iteration (Puterman 6.5) with adaptive partial evaluation.

    Each iteration is one backup V <- T V (greedy step), then Jacobi sweeps
    V <- R_pi + gamma P_pi V on the greedy policy's contiguous rows until the
    sweep span drops below ``sweep_ratio`` times the backup's span, scaled down
    by the share of states whose action changed once that share is below
    ``settled_fraction`` (or until the final target, or ``evaluation_sweeps``).
    Starting from V = 0 the first backup needs only the rewards.

    Args:
        mdp: The MDP.
        tol: Bound on ||V - V*||_inf for the returned values.
        evaluation_sweeps: Cap on sweeps per policy.
        max_iterations: Backups before giving up (the last iterate is returned uncorrected).
        initial_values: Start V_0 [S]; default a lower bound on V* (monotone convergence).
        sweep_ratio: Evaluation accuracy relative to the last backup's span; 0 is policy iteration.
        settled_fraction: Share of changed actions below which evaluations tighten (0: never).
        evaluation: ``sweeps`` (the partial evaluation above) or ``chain``: each greedy policy
            evaluated exactly by its chain's components (:meth:`_Workspace.evaluate_chain`; policy
            iteration at the cost of one pass where the chain is nearly acyclic), by sweeps
            where a component is above ``CHAIN_BLOCK`` states.
        parallel: Force multi-threaded (True) or serial (False) kernels; default by size.
    """
    if evaluation not in ("sweeps", "chain"):
        raise ValueError(f"unknown evaluation {evaluation!r} (expected sweeps or chain)")
    ws = _Workspace(mdp, parallel=parallel)
    g = _g(mdp)
    floor = 0.5 * 2.0 * tol / g  # sweeps never need to go below half the final span target
    v = _start(ws, initial_values)
    out = np.empty_like(v)
    n = mdp.num_states
    if v.any():
        ws.policy[:] = -1
        lo, hi, changes = ws.backup(v, out, rows=True)
    else:
        (lo, hi), changes = ws.myopic(out), n
    backups = 1
    while g * (hi - lo) / 2.0 > tol and backups < max_iterations:
        v, out = out, v
        # Once few actions still change, the policy is nearly final: evaluate it more accurately.
        settled = 1.0 if settled_fraction <= 0 else min(1.0, changes / (settled_fraction * n))
        if evaluation == "sweeps" or not ws.evaluate_chain(v):
            ws.evaluate(v, max(sweep_ratio * (hi - lo) * settled, floor), evaluation_sweeps)
        lo, hi, changes = ws.backup(v, out, rows=True)
        backups += 1
    return _solution(ws, v, out, lo, hi, backups, g * (hi - lo) / 2.0 <= tol)


def policy_iteration(
    mdp: TabularMDP,
    tol: float = 1e-6,
    max_iterations: int = 10_000,
    initial_values: np.ndarray | None = None,
    *,
    parallel: bool | None = None,
) -> Solution:
    """Policy iteration (Puterman 6.4): every greedy policy is evaluated to the final accuracy."""
    return modified_policy_iteration(
        mdp,
        tol=tol,
        evaluation_sweeps=1 << 30,
        max_iterations=max_iterations,
        initial_values=initial_values,
        sweep_ratio=0.0,
        parallel=parallel,
    )


def _checked_policy(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """A deterministic policy [S] as contiguous int64, its shape and action range checked."""
    policy = np.ascontiguousarray(policy, dtype=np.int64)
    if policy.shape != (mdp.num_states,):
        raise ValueError(f"policy must have shape {(mdp.num_states,)}, got {policy.shape}")
    if policy.size and (policy.min() < 0 or policy.max() >= mdp.num_actions):
        raise ValueError("policy holds an action index out of range")
    return policy


def _check_slack(rewards: Sequence, slack: Sequence[float]) -> None:
    """One non-negative slack per objective but the last (the lexicographic solvers)."""
    if len(slack) != len(rewards) - 1:
        raise ValueError("lexicographic needs one slack per objective but the last")
    if any(d < 0 for d in slack):
        raise ValueError("slack must be non-negative")


def slack_mask(q: np.ndarray, values: np.ndarray, slack: float, tie: float, live: np.ndarray) -> np.ndarray:
    """The slack rule of Section III, the one home of it: the actions a of state s with
    max_a' Q_i(s, a') - Q_i(s, a) <= delta_i, plus a solver margin tie * max(1, |V_i(s)|) so that
    exact ties are kept with delta_i = 0; rows outside ``live`` keep every action, bool [S, A].

    Args:
        q: Q_i [S, A] (-inf on masked actions).
        values: V_i = max_a Q_i [S].
        slack: delta_i [units of objective i].
        tie: Relative solver margin: the discounted solvers' value error bound (2 tol: V and
            Q each within tol), the SSP solvers' improvement threshold tol.
        live: States the rule applies to, bool [S] (non-terminal, and inside W for the SSP).
    """
    margin = slack + tie * np.maximum(1.0, np.abs(np.where(live, values, 0.0)))
    return (q >= values[:, None] - margin[:, None]) | ~live[:, None]


def policy_evaluation(
    mdp: TabularMDP,
    policy: np.ndarray,
    rewards: np.ndarray | None = None,
    tol: float = 1e-8,
    max_iterations: int = 1_000_000,
    *,
    parallel: bool | None = None,
) -> np.ndarray:
    """V^pi for a deterministic policy, by Jacobi sweeps V <- R_pi + gamma P_pi V.

    Stops with the span bounds applied to T_pi, so ||V - V^pi||_inf <= tol.
    ``rewards`` [S, A] overrides the MDP's reward (e.g. to evaluate a constraint objective).
    """
    policy = _checked_policy(mdp, policy)
    ws = _Workspace(mdp, rewards=rewards, parallel=parallel)
    ws.policy_rows(policy)
    g = _g(mdp)
    v = np.zeros(mdp.num_states)
    n, lo, hi = ws.evaluate(v, 2.0 * tol / g, max_iterations)
    if g * (hi - lo) / 2.0 <= tol:
        v[~ws.terminal] += g * (hi + lo) / 2.0
    return v


SOLVERS: dict[str, Callable[..., Solution]] = {
    "mpi": modified_policy_iteration,
    "pi": policy_iteration,
    "vi": value_iteration,
}
"""Solver functions by the ``method`` name accepted by :func:`solve`."""


def solve(
    mdp: TabularMDP, tol: float = 1e-6, method: str = "mpi", *, parallel: bool | None = None
) -> Solution:
    """Solve with the named method: ``mpi`` (default), ``pi`` or ``vi``."""
    try:
        fn = SOLVERS[method]
    except KeyError:
        raise ValueError(f"unknown solver method {method!r} (expected one of {sorted(SOLVERS)})") from None
    return fn(mdp, tol=tol, parallel=parallel)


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

    After objective i, actions are kept by :func:`slack_mask`: where
    max_a' Q_i(s, a') - Q_i(s, a) <= delta_i, plus the margin 2 tol * max(1, |V_i(s)|) (V and Q
    are each within tol), so slack 0 keeps exact ties. Terminal states keep their action set.
    """
    _check_slack(rewards, slack)
    mask = mdp.action_mask.copy()
    live = ~mdp.terminal
    sols, masks = [], []
    for i, r in enumerate(rewards):
        sol = solve(mdp.with_rewards(r).with_action_mask(mask), tol=tol, method=method)
        sols.append(sol)
        masks.append(mask)
        if i < len(slack):
            mask = mask & slack_mask(sol.q, sol.values, slack[i], 2.0 * tol, live)
    return LexSolution(tuple(sols), tuple(masks))


# -- Goal-reaching (SSP) solvers ------------------------------------------------------------------
#
# An SSP (Bertsekas & Tsitsiklis 1991) has costs -R >= 0 and no discount. With zero-cost cycles
# (a loop through unflagged pairs costs nothing on o_C) the Bellman equation has many solutions
# and value iteration from 0 converges to the optimum over *all* policies, which may never arrive.
# The optimum over proper policies, J^ (Bertsekas & Yu 2016), is the only fixed point of T that
# is >= J^, so a proper policy mu with T J_mu = J_mu is optimal among proper policies. Policy
# iteration that switches an action only on a strict improvement keeps every policy proper: a
# closed class E of the new policy that avoids the goal would need a switched state in E (else
# E is closed under the old, proper policy), and summing T_mu' J_mu <= J_mu over E's stationary
# distribution gives a negative expected cost on E, impossible with costs >= 0. So: start from
# a proper policy, evaluate it exactly (component by component of its chain, or sparse LU),
# improve strictly, stop when nothing improves by more than tol. The stopping rule is exact (value
# iteration's residual bounds nothing here: T is no contraction), and the number of iterations
# is that of policy iteration.


@dataclass(frozen=True, eq=False)
class GoalReach:
    """Where a terminal (goal) state can be reached with probability 1, and a way to do it."""

    reach: np.ndarray
    """W: terminal states and the states from which some policy reaches one almost surely, bool [S]."""
    action_mask: np.ndarray
    """A_W(s): valid actions of a non-terminal state of W whose successors all lie in W (they keep
    the episode inside W); terminal states keep their valid actions; empty outside W, bool [S, A]."""
    policy: np.ndarray
    """A proper policy on W: each state takes an action of A_W that can reach a state one step
    nearer (in transitions) to a terminal one; elsewhere the first valid action, int64 [S]."""


def goal_reach(mdp: TabularMDP, action_mask: np.ndarray | None = None) -> GoalReach:
    """The almost-sure reachability set W of the terminal states, by the nested fixpoint
    nu U. mu R. terminal | {s : exists a, Post(s, a) within U and meeting R} (Baier & Katoen,
    Principles of Model Checking, Alg. 45), each inner fixpoint one backward breadth-first search.

    With the MDP's own valid actions (``action_mask`` None) the result is computed once per MDP
    object and kept on it, read-only (every deployment solve on an environment starts from it).

    Args:
        mdp: The MDP; its terminal states are the goal.
        action_mask: Actions to consider, bool [S, A] (default: the MDP's valid actions).
    """
    if action_mask is not None:
        return _goal_reach(mdp, action_mask)
    cached = mdp.__dict__.get("_goal_reach")  # the instance dict, as functools.cached_property
    if cached is None:
        cached = _goal_reach(mdp, mdp.action_mask)
        for array in (cached.reach, cached.action_mask, cached.policy):
            array.flags.writeable = False
        mdp.__dict__["_goal_reach"] = cached
    return cached


def _goal_reach(mdp: TabularMDP, action_mask: np.ndarray) -> GoalReach:
    t = mdp.transitions
    mask = np.ascontiguousarray(action_mask, dtype=np.bool_)
    terminal = np.ascontiguousarray(mdp.terminal, dtype=np.bool_)
    inside = np.ones(mdp.num_states, dtype=bool)
    while True:
        stays = (inside[t.successors] | (t.probabilities <= 0)).all(axis=2)
        allowed = np.ascontiguousarray(mask & stays & ~terminal[:, None])
        rank, via = _kernels.reverse_bfs(t.successors, t.probabilities, allowed, terminal)
        reached = rank >= 0
        if np.array_equal(reached, inside):
            break
        inside = reached
    allowed[terminal] = mask[terminal]
    policy = np.where(via >= 0, via, mask.argmax(axis=1)).astype(np.int64)
    return GoalReach(reached, allowed, policy)


def _proper_values(mdp: TabularMDP, rewards: np.ndarray, policy: np.ndarray, live: np.ndarray) -> np.ndarray:
    """V^pi [S] of a policy that is proper on ``live`` (whose successors stay in live or terminal
    states), undiscounted; 0 elsewhere.

    Component by component of pi's chain (:func:`~av_clpf.core._kernels.chain_values`: linear in
    S when the chain is nearly acyclic, as a policy heading for a goal is); a chain with a
    component above ``CHAIN_BLOCK`` states is solved as (I - P_pi) V = R_pi by sparse LU instead.
    """
    t = mdp.transitions
    succ, prob = t.successors, t.probabilities
    values, ok = _kernels.chain_values(succ, prob, rewards, policy, ~live, CHAIN_BLOCK, 1.0)
    if ok:
        return values
    idx = np.flatnonzero(live)
    values = np.zeros(mdp.num_states)
    index = np.full(mdp.num_states, -1, dtype=np.int64)
    index[idx] = np.arange(idx.size)
    act = policy[idx]
    cols = index[t.successors[idx, act]]  # [L, K]; -1 at terminal successors (V = 0)
    prob = t.probabilities[idx, act]
    at = np.broadcast_to(np.arange(idx.size)[:, None], cols.shape)
    keep = (cols >= 0) & (prob > 0)
    n = idx.size
    m = sp.csc_matrix((-prob[keep], (at[keep], cols[keep])), shape=(n, n)) + sp.identity(n, format="csc")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MatrixRankWarning)  # an improper policy: refused below
        v = np.atleast_1d(spsolve(m, rewards[idx, act]))
    if not np.isfinite(v).all():
        raise RuntimeError("policy evaluation failed: the policy is not proper (a goal-avoiding loop)")
    values[idx] = v
    return values


def _checked_rewards(mdp: TabularMDP, rewards: np.ndarray) -> np.ndarray:
    rewards = np.ascontiguousarray(rewards, dtype=np.float64)
    if rewards.shape != mdp.rewards.shape:
        raise ValueError(f"rewards must have shape {mdp.rewards.shape}, got {rewards.shape}")
    return rewards


def _ssp_iterate(
    mdp: TabularMDP,
    rewards: np.ndarray,
    mask: np.ndarray,
    reach: np.ndarray,
    policy: np.ndarray,
    tol: float,
    max_iterations: int,
) -> Solution:
    """Strict-improvement policy iteration on W from a policy proper there (see the section note)."""
    if max_iterations < 1:
        raise ValueError("max_iterations must be at least 1")
    rewards = _checked_rewards(mdp, rewards)
    live = reach & ~mdp.terminal
    if (rewards[live[:, None] & mask] > 0).any():
        raise ValueError(
            "the goal-reaching (SSP) solvers need rewards <= 0 (costs) on non-terminal states; "
            "a positive reward needs a discount (DeployConfig objective 'discounted')"
        )
    t = mdp.transitions
    n, a, k = t.successors.shape
    q_values = _kernels.q_values if _parallel(n * a * k, PARALLEL_MIN_ENTRIES) else _kernels.q_values_serial
    mask = np.ascontiguousarray(mask, dtype=np.bool_)
    terminal = np.ascontiguousarray(mdp.terminal, dtype=np.bool_)
    idx = np.flatnonzero(live)
    policy = policy.copy()
    for it in range(1, max_iterations + 1):
        values = _proper_values(mdp, rewards, policy, live)
        q = np.empty(rewards.shape)
        q_values(t.successors, t.probabilities, t.width, rewards, mask, terminal, 1.0, values, q)
        best = q[idx].argmax(axis=1)
        gain = q[idx, best] - values[idx]
        switch = gain > tol * np.maximum(1.0, np.abs(values[idx]))
        if not switch.any() or it == max_iterations:
            break
        policy[idx[switch]] = best[switch]
    values[~reach] = -np.inf
    return Solution(values, q, policy, it)


def ssp_policy_evaluation(
    mdp: TabularMDP, policy: np.ndarray, rewards: np.ndarray | None = None
) -> np.ndarray:
    """Undiscounted V^pi [S] of a deterministic policy: E[sum of R until a terminal state].

    Exact (one component-wise or sparse LU solve) where pi reaches a terminal state with
    probability 1; -inf where it does not (its expected total reward is undefined there, or
    infinite with rewards < 0). ``rewards`` [S, A] overrides the MDP's (e.g. violations).
    """
    policy = _checked_policy(mdp, policy)
    rewards = _checked_rewards(mdp, mdp.rewards if rewards is None else rewards)
    chosen = np.zeros(mdp.action_mask.shape, dtype=bool)
    chosen[np.arange(mdp.num_states), policy] = True
    proper = goal_reach(mdp, chosen).reach
    values = _proper_values(mdp, rewards, policy, proper & ~mdp.terminal)
    values[~proper] = -np.inf
    return values


def ssp_policy_iteration(mdp: TabularMDP, tol: float = 1e-9, max_iterations: int = 1_000) -> Solution:
    """The best proper policy of the undiscounted MDP (an SSP; rewards must be <= 0).

    Maximises E[sum of R until a terminal state] over the policies that reach one with
    probability 1, from every state of W (:func:`goal_reach`), starting from W's proper policy.

    Args:
        mdp: The MDP (its discount is not used).
        tol: An action replaces the current one only if it improves V(s) by more than
            tol * max(1, |V(s)|); the result is optimal up to that.
        max_iterations: Policy improvements before giving up (the last policy is still proper).

    Returns:
        Values -inf outside W (no proper policy exists there), Q on A_W (-inf on actions that
        leave W), and the policy (the first valid action outside W).
    """
    wr = goal_reach(mdp)
    return _ssp_iterate(mdp, mdp.rewards, wr.action_mask, wr.reach, wr.policy, tol, max_iterations)


def lexicographic_ssp(
    mdp: TabularMDP,
    rewards: Sequence[np.ndarray],
    slack: Sequence[float],
    tol: float = 1e-9,
    max_iterations: int = 1_000,
) -> LexSolution:
    """The lexicographic MDP of Section III over proper policies, undiscounted (rewards <= 0).

    Objective i is optimised by :func:`ssp_policy_iteration` over A_i, and
    A_{i+1}(s) = {a in A_i(s) : max_a' Q_i(s, a') - Q_i(s, a) <= delta_i} as in the paper
    (:func:`slack_mask`, with the solver margin tol * max(1, |V_i(s)|)). A_1 = A_W keeps
    episodes inside W. Every A_i holds
    a proper policy (objective i-1's optimum, whose Q equals V), so the final policy is proper:
    from W it reaches a terminal state with probability 1, whatever the objectives reward.

    Slack is per state: a kept action gives up at most delta_i of Q_i at that decision, so the
    final policy pi loses at most delta_i * E_pi[steps to the goal] of V_i from any state
    (V_i - V_i^pi = E_pi[sum of the per-step Q_i gaps]); with delta_i = 0, nothing.

    Outside W values are -inf, the masks keep the valid actions and the policy is a placeholder
    (the first valid action): no policy reaches the goal almost surely from there.
    """
    _check_slack(rewards, slack)
    wr = goal_reach(mdp)
    live = wr.reach & ~mdp.terminal
    mask, policy = wr.action_mask, wr.policy
    outside = ~wr.reach
    sols, masks = [], []
    for i, r in enumerate(rewards):
        sol = _ssp_iterate(mdp, r, mask, wr.reach, policy, tol, max_iterations)
        sols.append(sol)
        masks.append(np.where(outside[:, None], mdp.action_mask, mask))
        if i < len(slack):
            mask = mask & slack_mask(sol.q, sol.values, slack[i], tol, live)
            policy = sol.policy
    return LexSolution(tuple(sols), tuple(masks))
