"""The deployment LMDP (Section V-D): lexicographic [-C-hat, R] with slack delta and threshold mu."""

from __future__ import annotations

import numpy as np

from av_clpf.core.config import DeployConfig
from av_clpf.core.mdp import TabularMDP
from av_clpf.core.solvers import lexicographic, solve


def constraint_objective(mdp: TabularMDP, c_hat: np.ndarray, config: DeployConfig) -> np.ndarray:
    """o_C's reward: -1[C-hat(s, a) > mu] minus a small per-step cost (so that waiting, e.g.
    against a wall until slip moves the agent, is not free)."""
    r = -(c_hat > config.threshold).astype(np.float64) - config.step_cost
    r[mdp.terminal] = 0.0
    return r


def deployment_policy(mdp: TabularMDP, c_hat: np.ndarray | None, config: DeployConfig) -> np.ndarray:
    """pi for M^D = <S, A, T, [-C-hat, R], <delta>, [o_C, o_R]>; the nominal policy if C-hat is None."""
    if c_hat is None:
        return solve(mdp).policy
    lex = lexicographic(mdp, [constraint_objective(mdp, c_hat, config), mdp.rewards], [config.slack])
    return lex.policy
