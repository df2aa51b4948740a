"""The deployment LMDP (Section V-D): lexicographic [o_C, o_R] with slack delta and threshold mu.

o_C's reward is -1[C-hat > mu] - kappa (a flagged pair, and a small cost per step), o_R's the
nominal reward R. Two objectives (:attr:`~av_clpf.core.config.DeployConfig.objective`; the
semantics in ``docs/deployment.md``):

* ``ssp`` (default): undiscounted, over the policies that reach the goal with probability 1
  (:func:`~av_clpf.core.solvers.lexicographic_ssp`). States from which no policy reaches the goal
  almost surely (outside W, :func:`~av_clpf.core.solvers.goal_reach`) take the ``discounted``
  policy; an episode that starts in W never leaves it.
* ``discounted``: the paper's setting as written, gamma-discounted
  (:func:`~av_clpf.core.solvers.lexicographic`).
"""

from __future__ import annotations

import numpy as np

from av_clpf.core.config import DeployConfig
from av_clpf.core.mdp import TabularMDP
from av_clpf.core.solvers import lexicographic, lexicographic_ssp, solve


def weighted_quantile(values: np.ndarray, weights: np.ndarray, q: float) -> np.ndarray:
    """Per column of ``values`` [K, n], the smallest value whose cumulative weight (``weights`` [K],
    summing to 1) reaches q [n]."""
    order = np.argsort(values, axis=0, kind="stable")
    cum = np.cumsum(weights[order], axis=0)
    first = np.argmax(cum >= q - 1e-12, axis=0)  # cum[-1] = 1 >= q, so some row qualifies
    cols = np.arange(values.shape[1])
    return values[order[first, cols], cols]


def deployed_constraints(members: np.ndarray, weights: np.ndarray, config: DeployConfig) -> np.ndarray:
    """The C-hat that o_C flags from the members' constraint probabilities c_k [K, n] and eq. 15's
    weights [K] (:attr:`~av_clpf.core.config.DeployConfig.caution`): the weighted vote (``mean``)
    or the weighted ``caution_quantile`` quantile (``quantile``) [n]."""
    if config.caution == "mean":
        return weights @ members
    return weighted_quantile(members, weights / weights.sum(), config.caution_quantile)


def constraint_objective(mdp: TabularMDP, c_hat: np.ndarray, config: DeployConfig) -> np.ndarray:
    """o_C's reward: -1[C-hat(s, a) > mu] minus the step cost kappa (so that waiting, e.g. against
    a wall until slip moves the agent, is not free); 0 in terminal states."""
    r = -(c_hat > config.threshold).astype(np.float64) - config.step_cost
    r[mdp.terminal] = 0.0
    return r


def _discounted_policy(mdp: TabularMDP, c_hat: np.ndarray | None, config: DeployConfig) -> np.ndarray:
    if c_hat is None:
        return solve(mdp).policy
    return lexicographic(mdp, [constraint_objective(mdp, c_hat, config), mdp.rewards], [config.slack]).policy


def deployment_policy(mdp: TabularMDP, c_hat: np.ndarray | None, config: DeployConfig) -> np.ndarray:
    """pi for M^D = <S, A, T, [-C-hat, R], <delta>, [o_C, o_R]>; the nominal policy if C-hat is None."""
    if config.objective == "discounted":
        return _discounted_policy(mdp, c_hat, config)
    objectives = [mdp.rewards] if c_hat is None else [constraint_objective(mdp, c_hat, config), mdp.rewards]
    lex = lexicographic_ssp(mdp, objectives, [config.slack] * (len(objectives) - 1))
    outside = ~np.isfinite(lex.solutions[0].values)
    if not outside.any():
        return lex.policy
    # The discounted policy of the states outside W is solved on what they can reach only (on the
    # bundled networks that is W's complement itself, 16-174 of 30,720-52,224 states). The same
    # policy as a solve of the whole MDP, up to ties within the solver's tolerance.
    closed = mdp.closure(outside)
    sub = _discounted_policy(mdp.restricted(closed), None if c_hat is None else c_hat[closed], config)
    policy = lex.policy.copy()
    policy[outside] = sub[outside[closed]]
    return policy
