"""The simulated human H = <eps, h, beta> (Section IV, eqs. 3-5).

The human supervises the agent's policy pi. At the current step (i = 0) they know the
agent's action exactly; i >= 1 steps ahead they believe the corrupted observer policy
(eq. 3): pi(s) with probability 1 - eps, else a uniformly random *other* valid action.
They expect CV^h(s) = E[sum_{i<h} C(s_i, a_i)] violations over their horizon of h
state-action pairs (eq. 4) and intervene with probability

    P(f = 1 | s) = E_{h ~ D_h, beta ~ D_beta} [1 - exp(-beta * CV^h(s))]      (eqs. 4, 5)

a monotone link that is 0 when no violation is foreseen, so interventions are sparse.
"""

from __future__ import annotations

import numpy as np

from av_clpf.core.config import HumanConfig
from av_clpf.core.domain import Environment
from av_clpf.core.lookahead import Lookahead
from av_clpf.core.mdp import TabularMDP
from av_clpf.core.priors import parse_prior


def observer_policy(mdp: TabularMDP, policy: np.ndarray, eps: float) -> np.ndarray:
    """The corrupted observer policy pi-hat(a | s) of eq. 3 as a stochastic [S, A] matrix."""
    s_idx = np.arange(mdp.num_states)
    valid = mdp.action_mask.astype(np.float64)
    others = valid.sum(axis=1) - 1.0
    probs = np.where(others[:, None] > 0, eps * valid / np.maximum(others, 1.0)[:, None], 0.0)
    probs[s_idx, policy] = np.where(others > 0, 1.0 - eps, 1.0)
    return probs


def expected_violations(
    mdp: TabularMDP,
    costs: np.ndarray,
    policy: np.ndarray,
    h_max: int,
    lookahead: np.ndarray | None = None,
) -> np.ndarray:
    """CV^h(s) for h = 1..h_max, all states at once: an [h_max, S] array (eqs. 4, 6, 8); pairs
    t >= 1 follow ``lookahead`` (pi itself when None). See :class:`~av_clpf.core.lookahead.Lookahead`."""
    return Lookahead(mdp, policy, lookahead).expected_costs(costs, h_max)


class SimulatedHuman:
    """Intervention probabilities of the simulated human for a given agent policy."""

    def __init__(self, config: HumanConfig, env: Environment) -> None:
        self.config = config
        self.env = env
        self.horizon_prior = parse_prior(config.horizon)

    def expected_violations(self, policy: np.ndarray) -> np.ndarray:
        """CV^h(s) under the observer policy, [h_max, S] (eq. 4)."""
        look = Lookahead(self.env.mdp, policy, observer_policy(self.env.mdp, policy, self.config.eps))
        return look.expected_costs(self.env.constraints.astype(np.float64), self.horizon_prior.h_max)

    def intervention_probability(self, policy: np.ndarray) -> np.ndarray:
        """P(f = 1 | s) for every state (eqs. 4, 5)."""
        cv = self.expected_violations(policy)
        pmf = self.horizon_prior.pmf[: len(cv)]
        p = np.zeros(cv.shape[1])
        for beta in self.config.beta:
            p += (pmf[:, None] * (1.0 - np.exp(-beta * cv))).sum(axis=0)
        return p / len(self.config.beta)
