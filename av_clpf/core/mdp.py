"""Tabular MDPs with one transition layout used everywhere.

Transitions are stored as fixed-width successor/probability arrays
``successors[S, A, K]`` and ``probabilities[S, A, K]`` (padding slots carry
probability 0 and point back at the state itself). The same data is exposed
as a CSR matrix of shape ``(S * A, S)`` for fast sparse products; rows are
ordered ``s * A + a``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class Transitions:
    """Sparse stochastic transition function T(s, a, s')."""

    successors: np.ndarray
    """Successor state indices, int32 [S, A, K] (stored C-contiguous)."""
    probabilities: np.ndarray
    """Probabilities of those successors, float64 [S, A, K]; rows sum to 1."""

    def __post_init__(self) -> None:
        if self.successors.shape != self.probabilities.shape or self.successors.ndim != 3:
            raise ValueError(
                "successors and probabilities must both have shape [S, A, K], got "
                f"{self.successors.shape} and {self.probabilities.shape}"
            )
        # Canonical dtypes and order: the kernels rely on them.
        object.__setattr__(self, "successors", np.ascontiguousarray(self.successors, dtype=np.int32))
        object.__setattr__(self, "probabilities", np.ascontiguousarray(self.probabilities, dtype=np.float64))

    @property
    def num_states(self) -> int:
        return int(self.successors.shape[0])

    @property
    def num_actions(self) -> int:
        return int(self.successors.shape[1])

    @cached_property
    def width(self) -> np.ndarray:
        """1 + the last successor slot with probability > 0, per (s, a), int32 [S, A] (0 for a
        row without any): the kernels read no slot past it."""
        nonzero = self.probabilities > 0
        k = nonzero.shape[-1]
        last = k - np.argmax(nonzero[..., ::-1], axis=-1)
        return np.ascontiguousarray(np.where(nonzero.any(axis=-1), last, 0), dtype=np.int32)

    @cached_property
    def matrix(self) -> sp.csr_matrix:
        """T as a CSR matrix of shape (S * A, S), row ``s * A + a``."""
        s, a, k = self.successors.shape
        m = sp.csr_matrix(
            (
                self.probabilities.reshape(-1).copy(),
                self.successors.reshape(-1).copy(),
                np.arange(0, s * a * k + 1, k, dtype=np.int64),
            ),
            shape=(s * a, s),
        )  # copies: sum_duplicates sorts in place
        m.sum_duplicates()
        m.eliminate_zeros()
        return m

    def policy_matrix(self, policy: np.ndarray) -> sp.csr_matrix:
        """P_pi as a CSR matrix (S, S) for a deterministic policy [S]."""
        s = self.num_states
        succ = self.successors[np.arange(s), policy]
        prob = self.probabilities[np.arange(s), policy]
        k = succ.shape[1]
        return sp.csr_matrix(
            (prob.reshape(-1), succ.reshape(-1), np.arange(0, s * k + 1, k, dtype=np.int64)),
            shape=(s, s),
        )

    def expectation(self, values: np.ndarray) -> np.ndarray:
        """sum_s' T(s, a, s') values[s'] for every (s, a): [S, A] (or [S, A, n])."""
        out = self.matrix @ values
        return out.reshape((self.num_states, self.num_actions) + values.shape[1:])

    def sample(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Draw one successor for each (state, action) pair."""
        prob = self.probabilities[states, actions]
        cum = np.cumsum(prob, axis=1)
        u = rng.random(len(states))[:, None] * cum[:, -1:]
        slot = (u >= cum).sum(axis=1)
        slot = np.minimum(slot, prob.shape[1] - 1)
        return self.successors[states, actions, slot]


@dataclass(frozen=True)
class TabularMDP:
    """A finite MDP <S, A, T, R> with absorbing terminal states and action masks.

    Terminal states are absorbing with zero reward; solvers fix their value to 0.
    Masked (invalid) actions are never chosen by any solver.
    """

    transitions: Transitions
    """T(s, a, s'), shared (with its cached CSR form) by derived MDPs."""
    rewards: np.ndarray
    """R(s, a), float64 [S, A]."""
    terminal: np.ndarray
    """Absorbing goal states, bool [S]."""
    action_mask: np.ndarray
    """Valid actions, bool [S, A]; every non-terminal state has at least one."""
    discount: float = 0.99
    """Discount factor gamma in (0, 1)."""
    action_names: tuple[str, ...] = field(default=())
    """Optional human-readable action names, length A."""

    def __post_init__(self) -> None:
        s, a = self.transitions.num_states, self.transitions.num_actions
        if self.rewards.shape != (s, a):
            raise ValueError(f"rewards must have shape {(s, a)}, got {self.rewards.shape}")
        if self.action_mask.shape != (s, a) or self.terminal.shape != (s,):
            raise ValueError("action_mask must be [S, A] and terminal [S]")
        if not 0.0 < self.discount < 1.0:
            raise ValueError(f"discount must lie in (0, 1), got {self.discount}")
        if not (self.action_mask.any(axis=1) | self.terminal).all():
            raise ValueError("every non-terminal state needs at least one valid action")
        if self.action_names and len(self.action_names) != a:
            raise ValueError("action_names must name every action")

    @property
    def num_states(self) -> int:
        return self.transitions.num_states

    @property
    def num_actions(self) -> int:
        return self.transitions.num_actions

    @cached_property
    def has_masked_actions(self) -> bool:
        return not bool(self.action_mask.all())

    @cached_property
    def has_terminal(self) -> bool:
        return bool(self.terminal.any())

    def with_rewards(self, rewards: np.ndarray) -> TabularMDP:
        """The same MDP with another reward function (transitions shared)."""
        return replace(self, rewards=np.asarray(rewards, dtype=np.float64))

    def with_action_mask(self, action_mask: np.ndarray) -> TabularMDP:
        """The same MDP with a restricted action set (transitions shared)."""
        return replace(self, action_mask=action_mask)

    def closure(self, states: np.ndarray) -> np.ndarray:
        """The states reachable from ``states`` (bool [S]) under any valid action, themselves
        included, bool [S]: a set whose values depend on nothing outside it."""
        t = self.transitions
        seen = np.asarray(states, dtype=bool).copy()
        frontier = np.flatnonzero(seen)
        while len(frontier):
            valid = self.action_mask[frontier]
            succ = t.successors[frontier][valid][t.probabilities[frontier][valid] > 0]
            frontier = np.unique(succ[~seen[succ]])
            seen[frontier] = True
        return seen

    def restricted(self, states: np.ndarray) -> TabularMDP:
        """The MDP on a closed set of states (bool [S], e.g. a :meth:`closure`), renumbered in
        order; every valid successor of a kept state must be kept."""
        keep = np.flatnonzero(states)
        index = np.full(self.num_states, -1, dtype=np.int64)
        index[keep] = np.arange(len(keep))
        succ = index[self.transitions.successors[keep]]
        prob = self.transitions.probabilities[keep]
        mask = self.action_mask[keep]
        if ((succ < 0) & (prob > 0) & mask[..., None]).any():
            raise ValueError("restricted: the states are not closed under the valid actions")
        own = np.arange(len(keep))[:, None, None]  # a dropped slot points back at its state
        return replace(
            self,
            transitions=Transitions(np.where(succ >= 0, succ, own), np.where(succ >= 0, prob, 0.0)),
            rewards=self.rewards[keep],
            terminal=self.terminal[keep],
            action_mask=mask,
        )

    def check(self, atol: float = 1e-9) -> None:
        """Raise ValueError unless every valid (s, a) row is a probability distribution."""
        p = self.transitions.probabilities
        if (p < -atol).any():
            raise ValueError("negative transition probabilities")
        sums = p.sum(axis=2)
        bad = np.abs(sums - 1.0) > atol
        bad &= self.action_mask
        if bad.any():
            s, a = np.argwhere(bad)[0]
            raise ValueError(f"T(s={s}, a={a}, .) sums to {sums[s, a]}, not 1")
        succ = self.transitions.successors
        if (succ < 0).any() or (succ >= self.num_states).any():
            raise ValueError("successor index out of range")


def from_dense(
    transition: np.ndarray,
    rewards: np.ndarray,
    terminal: np.ndarray | None = None,
    action_mask: np.ndarray | None = None,
    discount: float = 0.99,
) -> TabularMDP:
    """Build a TabularMDP from a dense T[S, A, S'] (for tests and small examples)."""
    transition = np.asarray(transition, dtype=np.float64)
    s, a, _ = transition.shape
    k = max(1, int((transition > 0).sum(axis=2).max()))
    order = np.argsort(-transition, axis=2, kind="stable")[:, :, :k]
    prob = np.take_along_axis(transition, order, axis=2)
    succ = np.where(prob > 0, order, np.arange(s)[:, None, None])
    return TabularMDP(
        transitions=Transitions(succ.astype(np.int64), prob),
        rewards=np.asarray(rewards, dtype=np.float64),
        terminal=np.zeros(s, bool) if terminal is None else np.asarray(terminal, bool),
        action_mask=np.ones((s, a), bool) if action_mask is None else np.asarray(action_mask, bool),
        discount=discount,
    )


def random_sparse_mdp(
    num_states: int,
    num_actions: int,
    num_successors: int,
    rng: np.random.Generator,
    discount: float = 0.99,
) -> TabularMDP:
    """A random sparse MDP (used by ``av-clpf bench``): uniform successors, Dirichlet probabilities."""
    succ = rng.integers(0, num_states, size=(num_states, num_actions, num_successors))
    prob = rng.dirichlet(np.ones(num_successors), size=(num_states, num_actions))
    rewards = rng.random((num_states, num_actions))
    return TabularMDP(
        transitions=Transitions(succ.astype(np.int64), prob),
        rewards=rewards,
        terminal=np.zeros(num_states, bool),
        action_mask=np.ones((num_states, num_actions), bool),
        discount=discount,
    )
