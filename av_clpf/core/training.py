"""Algorithm 1 (MB-CLPF): collect feedback, aggregate, train, re-plan with R^T.

pi_0 <- ComputePolicy(D, R)
for i = 0, 1, ...:
    F_i <- CollectInterventionFeedback(pi_i, K)        # feedback.collect_feedback
    D <- D u (F_i, pi_i)                               # feedback.FeedbackData.add
    Train(C_theta1, I_theta2; D, h)                     # ensemble.ConstraintEnsemble.fit
    R^T <- w_R R + w_I I-hat + w_E E                    # training_reward
    pi_{i+1} <- CalculatePolicy(D, R^T)
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm.auto import tqdm

from av_clpf.core.agents import agent_prior
from av_clpf.core.config import HumanConfig, TrainConfig
from av_clpf.core.domain import Environment
from av_clpf.core.ensemble import ConstraintEnsemble
from av_clpf.core.evaluation import constraint_scores
from av_clpf.core.feedback import FeedbackData, collect_feedback
from av_clpf.core.human import SimulatedHuman, expected_violations
from av_clpf.core.metrics import intervention_scores
from av_clpf.core.solvers import solve


def predict_constraints(ensemble: ConstraintEnsemble | None, env: Environment) -> np.ndarray | None:
    """C-hat(s, a) over every valid non-terminal pair of an environment, [S, A] (eq. 15)."""
    if ensemble is None:
        return None
    s, a = env.all_pairs()
    c_hat = np.zeros(env.mdp.action_mask.shape)
    if len(s):
        c_hat[s, a] = ensemble.constraint_probability(env.features(s, a))
    return c_hat


def intervention_penalty(
    ensemble: ConstraintEnsemble, c_hat_members: np.ndarray, env: Environment, policy: np.ndarray, mu: float
) -> np.ndarray:
    """I-hat(s, a) = -1[f-hat(s, a) > mu], f-hat from CV^h with first action a, then pi (Section V-C)."""
    mdp = env.mdp
    cv_a = []
    for k, h in enumerate(ensemble.horizons):
        costs = c_hat_members[k]
        tail = expected_violations(mdp, costs, policy, int(h) - 1)[-1] if h > 1 else np.zeros(mdp.num_states)
        cv_a.append(costs + mdp.transitions.expectation(tail))
    member_probs = ensemble.link_probability(np.stack(cv_a).reshape(len(cv_a), -1))  # [K, S * A]
    prob = (ensemble.weights @ member_probs).reshape(mdp.action_mask.shape)
    return -(prob > mu).astype(np.float64)


def training_reward(
    env: Environment,
    ensemble: ConstraintEnsemble,
    policy: np.ndarray,
    config: TrainConfig,
) -> np.ndarray:
    """R^T = w_R R + w_I I-hat + w_E E, the linear-scalarized training MOMDP M^T (Section IV-A-1)."""
    mdp = env.mdp
    reward = config.w_reward * mdp.rewards
    if config.w_exploration == 0 and config.w_intervention == 0:
        return reward
    s, a = env.all_pairs()
    phi = env.features(s, a)
    members = ensemble.member_constraint_probs(phi)
    if config.w_exploration:
        bonus = np.zeros(mdp.action_mask.shape)
        bonus[s, a] = ensemble.exploration_bonus(phi, members)
        reward = reward + config.w_exploration * bonus
    if config.w_intervention:
        full = np.zeros((len(members),) + mdp.action_mask.shape)
        full[:, s, a] = members
        reward = reward + config.w_intervention * intervention_penalty(
            ensemble, full, env, policy, config.threshold
        )
    reward[mdp.terminal] = 0.0
    return reward


@dataclass
class TrainResult:
    """What Algorithm 1 returns, with per-epoch metrics (Table I)."""

    agent: str
    ensemble: ConstraintEnsemble | None
    epochs: list[dict] = field(default_factory=list)
    policy: np.ndarray | None = None


def _progress(total: int, desc: str, show: bool | None):
    show = sys.stderr.isatty() if show is None else show
    return tqdm(total=total, desc=desc, disable=not show, leave=False, dynamic_ncols=True)


def train_agent(
    env: Environment,
    agent: str,
    human: HumanConfig,
    config: TrainConfig,
    seed: int,
    progress: bool | None = None,
) -> TrainResult:
    """Run Algorithm 1 for one agent on one environment. Baselines (ignorant, oracle) skip it."""
    prior = agent_prior(agent)
    if prior is None:
        return TrainResult(agent, None)
    torch.set_num_threads(config.torch_threads)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(int(seed))
    mdp = env.mdp
    ensemble = ConstraintEnsemble(prior, config.learner, env.feature_dim, gen)
    simulated = SimulatedHuman(human, env)
    lc = config.learner
    data = FeedbackData(mdp, int(ensemble.horizons.max()), lc.observer_eps, lc.occupancy_floor)
    policy = solve(mdp).policy  # pi_0 from the nominal reward (line 3)
    result = TrainResult(agent, ensemble, policy=policy)
    bar = _progress(config.epochs, f"train {agent}", progress)
    for epoch in range(1, config.epochs + 1):
        t0 = time.perf_counter()
        p_true = simulated.intervention_probability(policy)
        fb = collect_feedback(env, policy, p_true, config.episodes_per_epoch, rng)  # line 6
        data.add(fb, policy, p_true)  # line 7
        assembled = data.assemble()
        pairs = assembled.pairs
        phi = env.features(pairs // mdp.num_actions, pairs % mdp.num_actions)
        losses = ensemble.fit(assembled, phi, rng)  # line 8
        pred = ensemble.intervention_probability(assembled, phi)
        i_model = intervention_scores(pred, assembled.n1, assembled.n0)
        i_true = intervention_scores(assembled.true_probability, assembled.n1, assembled.n0)
        c_hat = predict_constraints(ensemble, env)
        metrics = {
            "epoch": epoch,
            "i_acc": i_model["acc"],
            "i_auc": i_model["auc"],
            "i_logloss": i_model["logloss"],
            "i_acc_true": i_true["acc"],
            "i_auc_true": i_true["auc"],
            "i_logloss_true": i_true["logloss"],
            **constraint_scores(env, c_hat, config.threshold),
            "interventions": fb.interventions,
            "intervention_rate": fb.intervention_rate,
            "interventions_per_episode": fb.interventions / fb.episodes,
            "visits": int(len(fb.states)),
            "training_violations_per_episode": float(fb.violations.sum()) / fb.episodes,
            "member_horizons": ensemble.horizons.tolist(),
            "member_weights": ensemble.weights.tolist(),
            "horizon_posterior": {str(h): p for h, p in ensemble.horizon_posterior().items()},
            "loss_f": losses["loss_f"],
            "loss_c": losses["loss_c"],
        }
        policy = solve(mdp.with_rewards(training_reward(env, ensemble, policy, config))).policy  # 9-10
        metrics["seconds"] = time.perf_counter() - t0
        result.epochs.append(metrics)
        bar.set_postfix(c_acc=f"{metrics['c_acc']:.3f}", i_rate=f"{metrics['intervention_rate']:.2f}")
        bar.update()
    bar.close()
    result.policy = policy
    return result
