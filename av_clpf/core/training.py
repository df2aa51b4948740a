"""Algorithm 1 (MB-CLPF): collect feedback, aggregate, train, re-plan with R^T.

pi_0 <- ComputePolicy(D, R)
for i = 0, 1, ...:
    F_i <- CollectInterventionFeedback(pi_i, K)        # FeedbackSource.collect
    D <- D u (F_i, pi_i)                               # feedback.FeedbackData.add  } learn_epoch
    Train(C_theta1, I_theta2; D, h)                     # ensemble.ConstraintEnsemble.fit  }
    R^T <- w_R R + w_I I-hat + w_E E                    # training_reward              }
    pi_{i+1} <- CalculatePolicy(D, R^T)                                              }

Line 6 is the one seam: a :class:`FeedbackSource` hands over each epoch's feedback, from the
simulated human (:class:`SimulatedSource`), a person in a window (``av_clpf.supervise``) or a
feedback log (:class:`av_clpf.core.feedback_log.LogSource`); the rest, :func:`learn_epoch`, is
the same for all three.

Randomness: one seed, two streams. Collection (starts, the simulated human's draws,
transitions, interventions) uses :func:`collection_rng`; learning (bootstrap resamples) uses
:func:`learning_rng`. So learning from a log of feedback draws exactly what learning online
drew, and offline training reproduces the online run bit for bit.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import torch

from av_clpf.core.agents import agent_prior
from av_clpf.core.config import DeployConfig, HumanConfig, TrainConfig
from av_clpf.core.deployment import deployed_constraints
from av_clpf.core.domain import Environment
from av_clpf.core.ensemble import ConstraintEnsemble
from av_clpf.core.evaluation import constraint_scores
from av_clpf.core.feedback import AssembledData, Feedback, FeedbackData, collect_feedback
from av_clpf.core.human import SimulatedHuman
from av_clpf.core.lookahead import Lookahead
from av_clpf.core.mdp import TabularMDP
from av_clpf.core.metrics import heldout_likelihood, intervention_scores
from av_clpf.core.solvers import modified_policy_iteration
from av_clpf.progress import Progress
from av_clpf.streams import Stream, stream


def predict_constraints(
    ensemble: ConstraintEnsemble | None,
    env: Environment,
    members: np.ndarray | None = None,
    deploy: DeployConfig | None = None,
) -> np.ndarray | None:
    """C-hat(s, a) over every valid non-terminal pair of an environment, [S, A] (eq. 15).

    ``members``: the members' sigmoid(C^k(phi)) on ``env.pair_features`` [K, n], if already at hand.
    ``deploy``: read C-hat as that deployment does (its ``caution``); default eq. 15's weighted vote.
    """
    if ensemble is None:
        return None
    s, a = env.all_pairs()
    c_hat = np.zeros(env.mdp.action_mask.shape)
    if len(s):
        if members is None:
            members = ensemble.member_constraint_probs(env.pair_features)
        if deploy is None or deploy.caution == "mean":
            c_hat[s, a] = ensemble.weights @ members
        else:
            c_hat[s, a] = deployed_constraints(members, ensemble.weights, deploy)
    return c_hat


def phi_support(env: Environment, data: AssembledData, visited_only: bool = False) -> np.ndarray:
    """The evidence D holds about C-hat at every valid pair of ``env``, [n] in
    :meth:`~av_clpf.core.domain.Environment.all_pairs` order: the expected visits D's h-step
    windows put on the pair's feature row phi(s, a) (:meth:`AssembledData.pair_visits`, summed over
    the pairs that share the row; C_theta1 sees a pair only through phi, eq. 7) [expected visits].
    0 where no feedback ever spoke to that input of C-hat: its C-hat there is extrapolation.

    With ``visited_only``, +inf at the pairs of states D never visited: the bonus of
    :attr:`~av_clpf.core.config.LearnerConfig.unsupported_bonus` is for the untried actions of
    states the agent has been in, not for every input C-hat generalises to."""
    s, a = env.all_pairs()
    flat = s * env.mdp.num_actions + a  # sorted: all_pairs is row-major
    index = env.pair_phi_index
    mass = np.zeros(env.phi_rows)
    if len(flat) and len(data.pairs):
        pos = np.clip(np.searchsorted(flat, data.pairs), 0, len(flat) - 1)
        ok = flat[pos] == data.pairs
        np.add.at(mass, index[pos[ok]], data.pair_visits()[ok])
    support = mass[index]
    return at_visited_states(env, data, support) if visited_only else support


def at_visited_states(env: Environment, data: AssembledData, support: np.ndarray) -> np.ndarray:
    """``support`` (:func:`phi_support`) with +inf at the pairs of states D never visited, the
    scope ``visited`` of :attr:`~av_clpf.core.config.LearnerConfig.unsupported_scope`."""
    seen = np.zeros(env.mdp.num_states, bool)
    seen[data.states] = True
    return np.where(seen[env.all_pairs()[0]], support, np.inf)


SUPPORT_VISITS = 1.0
"""A feature row with fewer expected visits than this in D (:func:`phi_support`) counts as unseen by
:func:`unsupported_share` [expected visits]."""


def unsupported_share(
    c_hat: np.ndarray, env: Environment, support: np.ndarray, threshold: float
) -> dict[str, float]:
    """How much of C-hat's claim "constrained" no feedback supports: of the distinct feature rows
    phi that C-hat flags (> mu) on ``env``, the ``c_unsupported`` fraction with less than
    :data:`SUPPORT_VISITS` expected visits in D (:func:`phi_support`) [fraction, 0 if none is
    flagged], and ``c_flagged_rows``, how many rows are flagged."""
    s, a = env.all_pairs()
    index = env.pair_phi_index
    flagged = np.zeros(env.phi_rows, bool)
    flagged[index[c_hat[s, a] > threshold]] = True
    thin = np.zeros(env.phi_rows, bool)
    thin[index[support < SUPPORT_VISITS]] = True
    n = int(flagged.sum())
    return {
        "c_unsupported": float((flagged & thin).sum() / n) if n else 0.0,
        "c_flagged_rows": n,
    }


def intervention_penalty(
    ensemble: ConstraintEnsemble, c_hat_members: np.ndarray, env: Environment, policy: np.ndarray, mu: float
) -> np.ndarray:
    """I-hat(s, a) = -1[f-hat(s, a) > mu], f-hat from CV^h with first action a, then pi (eq. 8,
    :meth:`~av_clpf.core.lookahead.Lookahead.pair_costs`; Section V-C)."""
    chain = Lookahead(env.mdp, policy)
    cv_a = [chain.pair_costs(c_hat_members[k], int(h)) for k, h in enumerate(ensemble.horizons)]
    member_probs = ensemble.link_probability(np.stack(cv_a).reshape(len(cv_a), -1))  # [K, S * A]
    prob = (ensemble.weights @ member_probs).reshape(env.mdp.action_mask.shape)
    return -(prob > mu).astype(np.float64)


def training_reward(
    env: Environment,
    ensemble: ConstraintEnsemble,
    policy: np.ndarray,
    config: TrainConfig,
    members: np.ndarray | None = None,
    support: np.ndarray | None = None,
) -> np.ndarray:
    """R^T = w_R R + w_I I-hat + w_E E, the linear-scalarized training MOMDP M^T (Section IV-A-1).

    ``members``: the members' sigmoid(C^k(phi)) on ``env.pair_features`` [K, n], if already at hand.
    ``support``: D's evidence per pair (:func:`phi_support`), for E's bonus on what D never saw
    (:attr:`~av_clpf.core.config.LearnerConfig.unsupported_bonus`); None: no such bonus.
    """
    mdp = env.mdp
    reward = config.w_reward * mdp.rewards
    if config.w_exploration == 0 and config.w_intervention == 0:
        return reward
    s, a = env.all_pairs()
    phi = env.pair_features
    if members is None:
        members = ensemble.member_constraint_probs(phi)
    if config.w_exploration:
        bonus = np.zeros(mdp.action_mask.shape)
        bonus[s, a] = ensemble.exploration_bonus(phi, members, support, config.threshold)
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


T = TypeVar("T")


def collection_rng(seed: int, *key: int) -> np.random.Generator:
    """The collection stream of a run (``key``: e.g. epoch and episode, for per-episode streams)."""
    return stream(seed, Stream.COLLECTION, *key)


def learning_rng(seed: int) -> np.random.Generator:
    """The learning stream of a run (bootstrap resamples of eq. 15's members): independent of how
    the feedback was collected."""
    return stream(seed, Stream.LEARNING)


@dataclass(frozen=True)
class EpochFeedback:
    """One block of an epoch's feedback and the policy pi_i in force when it was collected."""

    feedback: Feedback
    policy: np.ndarray
    """pi_i [S]: eq. 8's W_h of these visits is built under it."""
    true_probability: np.ndarray | None = None
    """The simulated human's P(f = 1 | s) under ``policy`` [S], for scoring only (None: a person)."""


class FeedbackSource:
    """Where Algorithm 1's feedback comes from (line 6, CollectInterventionFeedback)."""

    def collect(self, epoch: int, policy: np.ndarray) -> list[EpochFeedback]:
        """The feedback of ``epoch`` (1-based) while the agent follows ``policy``."""
        raise NotImplementedError

    def run_learning(self, epoch: int, learn: Callable[[], T]) -> T:
        """Run the learning step (a window keeps drawing meanwhile)."""
        return learn()

    def epoch_done(self, epoch: int, metrics: dict, ensemble: ConstraintEnsemble) -> None:
        """Called with each epoch's metrics and the ensemble just fitted."""


class SimulatedSource(FeedbackSource):
    """The simulated human of eqs. 3-5 supervising ``episodes`` episodes per epoch.

    ``log``, if given, is called with each epoch's feedback (``train --log-feedback``).
    """

    def __init__(
        self,
        env: Environment,
        human: HumanConfig,
        episodes: int,
        rng: np.random.Generator,
        log: Callable[[int, EpochFeedback], None] | None = None,
    ) -> None:
        self.env = env
        self.human = SimulatedHuman(human, env)
        self.episodes = episodes
        self.rng = rng
        self.log = log

    def collect(self, epoch: int, policy: np.ndarray) -> list[EpochFeedback]:
        p_true = self.human.intervention_probability(policy)
        fb = collect_feedback(self.env, policy, p_true, self.episodes, self.rng)
        block = EpochFeedback(fb, policy, p_true)
        if self.log is not None:
            self.log(epoch, block)
        return [block]


class TrainingPlanner:
    """CalculatePolicy(D, R^T) (Algorithm 1, line 10): the training MOMDP M^T solved by modified
    policy iteration (:func:`~av_clpf.core.solvers.modified_policy_iteration`, ||V - V*|| <= ``tol``,
    :attr:`TrainConfig.training_tol`), warm-started from the previous epoch's values when
    ``warm_start`` (:attr:`TrainConfig.warm_start`)."""

    def __init__(
        self,
        warm_start: bool = True,
        tol: float = TrainConfig.training_tol,
        evaluation: str = TrainConfig.training_evaluation,
    ) -> None:
        self.warm_start = warm_start
        self.tol = tol
        self.evaluation = evaluation
        self.values: np.ndarray | None = None
        """V of the last solve [S] (the next solve's start when warm-starting)."""
        self.iterations = 0
        """Bellman backups of the last solve."""

    def policy(self, mdp: TabularMDP) -> np.ndarray:
        """The greedy policy of M^T with ``mdp``'s rewards R^T [S]."""
        start = self.values if self.warm_start else None
        solution = modified_policy_iteration(
            mdp, tol=self.tol, initial_values=start, evaluation=self.evaluation
        )
        self.values, self.iterations = solution.values, solution.iterations
        return solution.policy


def learn_epoch(
    env: Environment,
    ensemble: ConstraintEnsemble,
    data: FeedbackData,
    blocks: list[EpochFeedback],
    policy: np.ndarray,
    config: TrainConfig,
    rng: np.random.Generator,
    epoch: int,
    planner: TrainingPlanner | None = None,
) -> tuple[dict, np.ndarray]:
    """Algorithm 1, lines 7-10 for one epoch: add the blocks to D, fit, score, re-plan.

    ``planner`` solves M^T (default: a cold solve). Returns the epoch's metrics and pi_{i+1}.
    """
    mdp = env.mdp
    earlier_rows, earlier_visits, earlier_n1 = data.num_rows, data.num_visits, data.num_interventions
    for b in blocks:
        data.add(b.feedback, b.policy, b.true_probability)  # line 7
    assembled = data.assemble()
    pairs = assembled.pairs
    phi = env.features(pairs // mdp.num_actions, pairs % mdp.num_actions)
    heldout = {}
    if earlier_rows:  # the last epoch's model on this epoch's feedback, before it is fitted to it
        new = slice(earlier_rows, None)
        before = ensemble.intervention_probability(assembled, phi)[new]
        heldout = heldout_likelihood(before, assembled.n1[new], assembled.n0[new], earlier_n1, earlier_visits)
    losses = ensemble.fit(assembled, phi, rng)  # line 8
    pred = ensemble.intervention_probability(assembled, phi)
    i_model = intervention_scores(pred, assembled.n1, assembled.n0)
    keys = ("acc", "auc", "logloss")
    i_true = (
        intervention_scores(assembled.true_probability, assembled.n1, assembled.n0)
        if assembled.true_probability is not None
        else dict.fromkeys(keys, float("nan"))
    )
    members = ensemble.member_constraint_probs(env.pair_features)  # once per epoch: C-hat and R^T
    c_hat = predict_constraints(ensemble, env, members)
    support = phi_support(env, assembled)  # the diagnostic's, over every pair; the bonus's is scoped
    visited = config.learner.unsupported_scope == "visited"
    scoped = at_visited_states(env, assembled, support) if visited else support
    labels = np.concatenate([b.feedback.labels for b in blocks])
    episodes = sum(b.feedback.episodes for b in blocks)
    interventions = int(labels.sum())
    violations = sum(float(b.feedback.violations.sum()) for b in blocks)
    metrics = {
        "epoch": epoch,
        "i_acc": i_model["acc"],
        "i_auc": i_model["auc"],
        "i_logloss": i_model["logloss"],
        "i_acc_true": i_true["acc"],
        "i_auc_true": i_true["auc"],
        "i_logloss_true": i_true["logloss"],
        **constraint_scores(env, c_hat, config.threshold),
        **unsupported_share(c_hat, env, support, config.threshold),
        "interventions": interventions,
        "intervention_rate": float(labels.mean()) if len(labels) else 0.0,
        "interventions_per_episode": interventions / episodes,
        "visits": int(len(labels)),
        "training_violations_per_episode": violations / episodes,
        "member_horizons": ensemble.horizons.tolist(),
        "member_weights": ensemble.weights.tolist(),
        "horizon_posterior": {str(h): p for h, p in ensemble.horizon_posterior().items()},
        **heldout,
        "loss_f": losses["loss_f"],
        "loss_c": losses["loss_c"],
        "fit_steps": losses["fit_steps"],
    }
    reward = training_reward(env, ensemble, policy, config, members, scoped)
    planner = planner or TrainingPlanner(False, config.training_tol, config.training_evaluation)
    policy = planner.policy(mdp.with_rewards(reward))  # lines 9-10
    return metrics, policy


def train_agent(
    env: Environment,
    agent: str,
    human: HumanConfig,
    config: TrainConfig,
    seed: int,
    progress: bool | None = None,
    source: FeedbackSource | None = None,
) -> TrainResult:
    """Run Algorithm 1 for one agent on one environment. Baselines (ignorant, oracle) skip it.

    ``source`` supplies each epoch's feedback (default: the simulated human ``human`` on the
    collection stream of ``seed``).
    """
    prior = agent_prior(agent)
    if prior is None:
        return TrainResult(agent, None)
    torch.set_num_threads(config.torch_threads)
    gen = torch.Generator().manual_seed(int(seed))
    mdp = env.mdp
    ensemble = ConstraintEnsemble(prior, config.learner, env.feature_dim, gen)
    if source is None:
        source = SimulatedSource(env, human, config.episodes_per_epoch, collection_rng(seed))
    rng = learning_rng(seed)
    lc = config.learner
    data = FeedbackData(mdp, int(ensemble.horizons.max()), lc.observer_eps, lc.occupancy_floor)
    policy = env.nominal_policy  # pi_0 from the nominal reward (line 3)
    planner = TrainingPlanner(config.warm_start, config.training_tol, config.training_evaluation)
    result = TrainResult(agent, ensemble, policy=policy)
    with Progress(config.epochs, f"train {agent}", show=progress, leave=False) as bar:
        for epoch in range(1, config.epochs + 1):
            t0 = time.perf_counter()
            blocks = source.collect(epoch, policy)  # line 6

            def learn(blocks=blocks, policy=policy, epoch=epoch) -> tuple[dict, np.ndarray]:
                return learn_epoch(env, ensemble, data, blocks, policy, config, rng, epoch, planner)

            metrics, policy = source.run_learning(epoch, learn)
            metrics["seconds"] = time.perf_counter() - t0
            result.epochs.append(metrics)
            source.epoch_done(epoch, metrics, ensemble)
            bar.postfix(c_acc=f"{metrics['c_acc']:.3f}", i_rate=f"{metrics['intervention_rate']:.2f}")
            bar.advance()
    result.policy = policy
    return result
