"""The contract between a domain (box-pushing, AV navigation) and the MB-CLPF core.

The core knows nothing about grids or roads. A domain hands it one
:class:`Environment` per map or network: a tabular MDP for the nominal task,
a feature map phi(s, a) for the constraint model, the true constraint set
(for the simulated human and for scoring only), what an intervention does,
and how episodes start.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from av_clpf.core.features import unique_rows
from av_clpf.core.mdp import TabularMDP

FeatureFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""phi(states [n], actions [n]) -> float32 [n, F]."""
InterveneFn = Callable[[np.ndarray, np.random.Generator], np.ndarray]
"""Where the human's intervention takes the agent: states [n] -> next states [n]."""
StartFn = Callable[[np.random.Generator, int], np.ndarray]
"""Draw n episode start states (with the goal encoded in the state)."""


@dataclass(frozen=True)
class Environment:
    """One map or network of a domain, lowered to what the core needs."""

    name: str
    """Short name used as the env key in results (e.g. ``train``, ``test1``)."""
    mdp: TabularMDP
    """The nominal MDP <S, A, T, R>; known hard constraints are masked actions."""
    feature_dim: int
    """Length F of phi(s, a)."""
    features: FeatureFn
    """phi(s, a): must not contain map-specific ids, so models transfer."""
    constraints: np.ndarray
    """True constraint set C as a bool [S, A] array (human and scoring only)."""
    intervene: InterveneFn
    """The effect of a human intervention in a state."""
    sample_starts: StartFn
    """Randomized episode starts (goal reachable by construction)."""
    max_steps: int
    """Episode length cap T [steps]."""
    meta: Any = None
    """The domain's typed metadata (:class:`gridworld.box_pushing.GridMeta`,
    :class:`av_clpf.road.metadata.AVMeta`): geometry for plots, the network for the continuous
    worlds. The core ignores it."""

    def __post_init__(self) -> None:
        if self.constraints.shape != self.mdp.action_mask.shape:
            raise ValueError("constraints must have shape [S, A]")

    def all_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Every valid (s, a) of non-terminal states, as two read-only index arrays (found once
        per environment)."""
        return self._all_pairs

    @cached_property
    def _all_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        valid = self.mdp.action_mask & ~self.mdp.terminal[:, None]
        s, a = np.nonzero(valid)
        s.flags.writeable = a.flags.writeable = False
        return s, a

    @cached_property
    def pair_features(self) -> np.ndarray:
        """phi(s, a) of every pair of :meth:`all_pairs`, in that order, float32 [n, F]; computed
        once per environment (every epoch's C-hat and R^T, and every evaluation, read it)."""
        return self.features(*self.all_pairs())

    @cached_property
    def nominal_policy(self) -> np.ndarray:
        """The optimal policy of the nominal MDP (``solve(mdp)``, Algorithm 1's pi_0), read-only
        int64 [S]; solved once per environment (every training run on it starts from it)."""
        from av_clpf.core.solvers import solve

        policy = solve(self.mdp).policy
        policy.flags.writeable = False
        return policy

    @cached_property
    def pair_phi_index(self) -> np.ndarray:
        """The distinct row of :attr:`pair_features` each pair has, int64 [n] (pairs sharing it
        are one input to C-hat)."""
        return unique_rows(self.pair_features)[1]

    @cached_property
    def phi_rows(self) -> int:
        """The number of distinct rows of :attr:`pair_features` (how many inputs C-hat sees)."""
        index = self.pair_phi_index
        return int(index.max()) + 1 if len(index) else 0
