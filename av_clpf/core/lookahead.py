"""Eq. 8's h-step look-ahead: the one home of CV^h and of its occupancy weights W_h.

CV^h_pi(s_0) = E[sum_{t<h} C(s_t, a_t)] (eqs. 4, 6, 8), where the first pair uses the agent's
own action a_0 = pi(s_0) (the human sees what the agent does now, Section IV) and the pairs
t >= 1 follow a look-ahead policy: pi itself (eq. 8 as written) or the corrupted observer
policy of eq. 3 (:func:`~av_clpf.core.human.observer_policy`). Mass that reaches a terminal
state stops there (terminal pairs cost nothing).

:class:`Lookahead` evaluates that one chain in its two orders:

* forward, :meth:`Lookahead.weights`: the occupancy weights
  W_h[j, s * A + a] = sum_{t<h} P(s_t = s, a_t = a | s_0 = starts[j]), so that
  CV^h(s_j) = W_h[j] . C (what the learner fits C-hat on, Algorithm 1 line 8);
* backward, :meth:`Lookahead.expected_costs` and :meth:`Lookahead.pair_costs`: W_h . c for
  every state at once by dynamic programming over the h steps (the simulated human's CV,
  eq. 4, and the intervention penalty I-hat's CV with a free first action, Section V-C).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import scipy.sparse as sp

from av_clpf.core.mdp import TabularMDP


class Lookahead:
    """The chain of eq. 8 under a deterministic policy pi and a look-ahead policy.

    Args:
        mdp: The MDP.
        policy: pi [S], the first pair's action (for :meth:`pair_costs`, any action).
        lookahead: The stochastic [S, A] policy of the pairs t >= 1 (eq. 3's observer);
            None: pi itself, one-hot (eq. 8 as written).
    """

    def __init__(self, mdp: TabularMDP, policy: np.ndarray, lookahead: np.ndarray | None = None) -> None:
        self.mdp = mdp
        self.policy = np.asarray(policy)
        self.follows_policy = lookahead is None
        if lookahead is None:
            lookahead = np.zeros(mdp.action_mask.shape)
            lookahead[np.arange(mdp.num_states), self.policy] = 1.0
        self.lookahead = lookahead

    # -- backward: W_h . c for every state -----------------------------------------------------
    def _tail_expectations(self, costs: np.ndarray, h_max: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(c, E[V^{h-1}(s') | s, a]) for h = 1..h_max: c is ``costs`` with terminal rows 0 and
        V^{h-1} the look-ahead's expected cost of h - 1 pairs, so CV^h with first action a is
        c[s, a] + E[V^{h-1}(s') | s, a]."""
        mdp = self.mdp
        costs = np.where(mdp.terminal[:, None], 0.0, costs)
        c_look = (self.lookahead * costs).sum(axis=1)
        tail = np.zeros(mdp.num_states)
        for _ in range(h_max):
            ev = mdp.transitions.expectation(tail)
            yield costs, ev
            tail = c_look + (self.lookahead * ev).sum(axis=1)
            tail[mdp.terminal] = 0.0

    def expected_costs(self, costs: np.ndarray, h_max: int) -> np.ndarray:
        """CV^h(s) = W_h(s) . c for h = 1..h_max and every state, first action pi(s): [h_max, S]."""
        s_idx = np.arange(self.mdp.num_states)
        out = np.empty((h_max, self.mdp.num_states))
        for h, (c, ev) in enumerate(self._tail_expectations(costs, h_max)):
            out[h] = c[s_idx, self.policy] + ev[s_idx, self.policy]
        out[:, self.mdp.terminal] = 0.0
        return out

    def pair_costs(self, costs: np.ndarray, h: int) -> np.ndarray:
        """CV^h with first action a at every (s, a), then the look-ahead: [S, A] (0 at terminal states)."""
        for step, (c, ev) in enumerate(self._tail_expectations(costs, h), start=1):
            if step == h:
                return c + ev
        raise ValueError(f"horizon must be >= 1, got {h}")

    # -- forward: the weights themselves -------------------------------------------------------
    def weights(self, starts: np.ndarray, h_max: int, floor: float = 0.0) -> list[sp.csr_matrix]:
        """W_h for h = 1..h_max: [len(starts), S * A] cumulative h-step pair occupancies.

        W_h[j, s * A + a] = sum_{t<h} P(s_t = s, a_t = a | s_0 = starts[j]), so that
        CV^h(s_j) = W_h[j] . C-hat (eq. 8). Entries below ``floor`` are dropped (each changes a
        CV by at most its own weight) [expected visits].
        """
        mdp = self.mdp
        s_count, a_count = mdp.num_states, mdp.num_actions
        live = (~mdp.terminal).astype(np.float64)
        rows = np.arange(s_count)
        first = sp.csr_matrix(
            (live, (rows, rows * a_count + self.policy)), shape=(s_count, s_count * a_count)
        )  # state -> the pair (s, pi(s))
        p_first = (sp.diags(live) @ mdp.transitions.policy_matrix(self.policy)).tocsr()
        if self.follows_policy:
            expand, p_look = first, p_first
        else:
            look = np.where(mdp.terminal[:, None], 0.0, self.lookahead)
            expand = sp.csr_matrix(
                (look.reshape(-1), (np.repeat(rows, a_count), np.arange(s_count * a_count))),
                shape=(s_count, s_count * a_count),
            )
            expand.eliminate_zeros()
            p_look = (expand @ mdp.transitions.matrix).tocsr()
        n = len(starts)
        d = sp.csr_matrix((np.ones(n), (np.arange(n), starts)), shape=(n, s_count))
        out, acc = [], None
        for t in range(h_max):
            step = d @ (first if t == 0 else expand)
            acc = step if acc is None else acc + step
            w = acc.tocsr()
            if floor > 0:
                w.data[w.data < floor] = 0.0
                w.eliminate_zeros()
            out.append(w)
            d = (d @ (p_first if t == 0 else p_look)).tocsr()
        return out
