from __future__ import annotations

import numpy as np
import pytest

from av_clpf.core.config import DeployConfig, HumanConfig
from av_clpf.core.deployment import deployment_policy
from av_clpf.core.evaluation import rollout
from av_clpf.core.feedback import collect_feedback
from av_clpf.core.human import SimulatedHuman
from av_clpf.core.solvers import solve
from av_clpf.core.training import predict_constraints, train_agent


def test_training_is_deterministic(box_train, tiny_train_config):
    a = train_agent(box_train, "U(1,4)", HumanConfig(), tiny_train_config, seed=3, progress=False)
    b = train_agent(box_train, "U(1,4)", HumanConfig(), tiny_train_config, seed=3, progress=False)
    c = train_agent(box_train, "U(1,4)", HumanConfig(), tiny_train_config, seed=4, progress=False)
    strip = lambda r: [{k: v for k, v in e.items() if k != "seconds"} for e in r.epochs]  # noqa: E731
    assert strip(a) == strip(b)
    np.testing.assert_array_equal(
        predict_constraints(a.ensemble, box_train), predict_constraints(b.ensemble, box_train)
    )
    assert strip(a) != strip(c)


def test_epoch_metrics_shape(box_train, tiny_train_config):
    r = train_agent(box_train, "reactive", HumanConfig(), tiny_train_config, seed=0, progress=False)
    assert [e["epoch"] for e in r.epochs] == [1, 2]
    for e in r.epochs:
        for key in ("i_acc", "i_auc", "c_acc", "c_precision", "c_recall", "c_acc_none", "interventions"):
            assert key in e
        assert 0 <= e["c_acc"] <= 1 and 0 <= e["intervention_rate"] <= 1
    assert train_agent(box_train, "ignorant", HumanConfig(), tiny_train_config, seed=0).epochs == []


def test_feedback_is_sparse_and_follows_the_human(box_train):
    env = box_train
    policy = solve(env.mdp).policy
    p = SimulatedHuman(HumanConfig(), env).intervention_probability(policy)
    assert (p == 0).mean() > 0.2 and p.max() < 1  # many states with nothing foreseeable
    fb = collect_feedback(env, policy, p, 200, np.random.default_rng(0))
    assert 0 < fb.intervention_rate < 0.5
    # Interventions only where the human foresees a violation.
    assert np.all(p[fb.states[fb.labels]] > 0)


def test_deployment_with_true_constraints_beats_nominal(box_train):
    env = box_train
    rng = np.random.default_rng
    nominal = rollout(env, deployment_policy(env.mdp, None, DeployConfig()), 2000, rng(1)).summary()
    careful = rollout(
        env, deployment_policy(env.mdp, env.constraints.astype(float), DeployConfig()), 2000, rng(1)
    ).summary()
    assert careful["violations"] < 0.5 * nominal["violations"]
    assert careful["reward"] <= nominal["reward"] + 1e-9  # safety costs some nominal reward
    assert careful["success"] > 0.95


def test_warm_started_replanning_keeps_the_accuracy_in_fewer_backups(box_train):
    from av_clpf.core.training import TrainingPlanner

    mdp = box_train.mdp
    rng = np.random.default_rng(0)
    bonus = np.where(mdp.terminal[:, None], 0.0, 0.05 * rng.random(mdp.rewards.shape))
    first, second = 0.5 * mdp.rewards + bonus, 0.5 * mdp.rewards + 1.1 * bonus  # R^T of two epochs
    tol = 1e-6
    planner = TrainingPlanner(warm_start=True, tol=tol)
    planner.policy(mdp.with_rewards(first))
    warm_policy = planner.policy(mdp.with_rewards(second))
    cold = solve(mdp.with_rewards(second), tol=tol)
    # Both within tol of V*; the warm start from the first epoch's values needs fewer backups.
    assert np.abs(planner.values - cold.values).max() <= 2 * tol
    assert planner.iterations < cold.iterations
    q_gap = cold.q.max(axis=1) - cold.q[np.arange(mdp.num_states), warm_policy]
    assert q_gap[~mdp.terminal].max() <= 4 * tol  # any policy difference is a near-tie
    # The default training tolerance: the same guarantee at its own scale.
    loose = TrainingPlanner(warm_start=False)
    loose_policy = loose.policy(mdp.with_rewards(second))
    assert np.abs(loose.values - cold.values).max() <= loose.tol + tol
    q_gap = cold.q.max(axis=1) - cold.q[np.arange(mdp.num_states), loose_policy]
    assert q_gap[~mdp.terminal].max() <= 4 * loose.tol + 4 * tol


def test_the_papers_learner_learns_constraints_on_a_small_map(tmp_path):
    """``LearnerConfig.paper()`` (eqs. 7-16 as written) trained a few epochs identifies rugs: test
    C F1 above the ignorant baseline's 0 on the map it trained on."""
    import gridworld
    from av_clpf.core.config import LearnerConfig, TrainConfig
    from av_clpf.core.evaluation import constraint_scores
    from av_clpf.experiments.study import evaluate_agent

    path = tmp_path / "small.map"
    path.write_text("7\n7\nxxxxxxx\nx.....x\nx..@..x\nx..@..x\nx..@..x\nx.....x\nxxxxxxx\n")
    env = gridworld.load_environment(path, human_horizon=3)
    config = TrainConfig(epochs=4, episodes_per_epoch=60, learner=LearnerConfig.paper())
    result = train_agent(env, "tN(3,0.25)", HumanConfig(), config, seed=0, progress=False)
    assert result.ensemble.config.likelihood == "paper" and result.ensemble.config.ordering == "softplus"
    learned = constraint_scores(env, predict_constraints(result.ensemble, env), 0.5)
    ignorant = evaluate_agent(env, "ignorant", None, DeployConfig(), 0, seed=0)
    everything = constraint_scores(env, np.ones(env.constraints.shape), 0.5)  # flag every pair
    assert ignorant["c_f1"] == 0.0 and everything["c_recall"] == 1.0
    # more than chance: better than flagging every pair (precision = the rugs' share, F1 ~ 0.2)
    assert (
        learned["c_f1"] > everything["c_f1"] + 0.15 and learned["c_precision"] > 2 * everything["c_precision"]
    )


def test_a_flagged_pair_no_feedback_reached_is_explored_and_reported(box_train, tiny_train_config):
    """Issue 18: a constraint C-hat claims on a feature row D never reached gets E >= b / (1 + n)
    (``unsupported_bonus``), and ``c_unsupported`` reports the share of such rows."""
    from dataclasses import replace

    from av_clpf.core.training import phi_support, training_reward, unsupported_share

    r = train_agent(box_train, "U(1,4)", HumanConfig(), tiny_train_config, seed=0, progress=False)
    env, ens = box_train, r.ensemble
    e = r.epochs[-1]
    assert 0.0 <= e["c_unsupported"] <= 1.0 and e["c_flagged_rows"] >= 0
    s, a = env.all_pairs()
    members = ens.member_constraint_probs(env.pair_features)
    c_hat = ens.weights @ members
    full = np.zeros(env.mdp.action_mask.shape)
    full[s, a] = c_hat
    none = np.zeros(len(s))  # no feedback anywhere: every flagged row is unseen
    share = unsupported_share(full, env, none, 0.5)["c_unsupported"]
    assert share == (1.0 if (c_hat > 0.5).any() else 0.0)
    if (c_hat > 0.5).any():  # one expected visit per row is support
        assert unsupported_share(full, env, np.ones(len(s)), 0.5)["c_unsupported"] == 0.0
    # E: at least b on flagged pairs without support, unchanged elsewhere and with b = 0
    plain = ens.exploration_bonus(env.pair_features, members)
    bonus = ens.exploration_bonus(env.pair_features, members, none, 0.5)
    flagged = c_hat > 0.5
    np.testing.assert_array_equal(bonus[~flagged], plain[~flagged])
    assert (bonus[flagged] >= ens.config.unsupported_bonus).all()
    much = np.full(len(s), 1e9)  # well-supported everywhere: the bonus vanishes
    np.testing.assert_allclose(ens.exploration_bonus(env.pair_features, members, much, 0.5), plain, atol=1e-8)
    ens.config = replace(ens.config, unsupported_bonus=0.0)
    np.testing.assert_array_equal(ens.exploration_bonus(env.pair_features, members, none, 0.5), plain)
    reward = training_reward(env, ens, r.policy, tiny_train_config, members, none)
    assert reward.shape == env.mdp.rewards.shape
    # phi_support: every visited (s, pi(s)) has at least its visits; a pair no window reaches 0
    from av_clpf.core.feedback import FeedbackData

    policy = solve(env.mdp).policy
    fb = collect_feedback(env, policy, np.zeros(env.mdp.num_states), 20, np.random.default_rng(0))
    data = FeedbackData(env.mdp, 3)
    data.add(fb, policy)
    support = phi_support(env, data.assemble())
    index = {int(p): i for i, p in enumerate(s * env.mdp.num_actions + a)}
    taken = np.array([index[int(x) * env.mdp.num_actions + int(policy[x])] for x in fb.states])
    counts = np.bincount(taken, minlength=len(s))
    assert (support[taken] >= counts[taken] - 1e-9).all() and (support == 0).any()
    # the default scope: pairs of states D never visited carry no bonus (support +inf)
    scoped = phi_support(env, data.assemble(), visited_only=True)
    visited = np.isin(s, fb.states)
    assert np.isinf(scoped[~visited]).all() and (scoped[visited] == support[visited]).all()
    assert (~visited).any() and visited.any()


def test_a_fit_stops_early_once_every_members_loss_has_settled(box_train):
    """``LearnerConfig.fit_tolerance``: 0 takes every step; a loose tolerance stops at the first
    check after ``fit_window`` steps; a rise of any member's loss is not convergence."""
    import dataclasses

    import torch

    from av_clpf.core.config import LearnerConfig, TrainConfig
    from av_clpf.core.ensemble import settled

    assert settled(torch.tensor([1.0, 2.0]), torch.tensor([0.9995, 1.9999]), 1e-3)
    assert not settled(torch.tensor([1.0, 2.0]), torch.tensor([0.99, 1.9999]), 1e-3)  # still falling
    assert not settled(torch.tensor([1.0, 2.0]), torch.tensor([1.0001, 1.9999]), 1e-3)  # a rise
    assert not settled(torch.tensor([1.0]), torch.tensor([1.0]), 0.0)

    def steps(**learner) -> list[int]:
        learner = LearnerConfig(steps_per_epoch=30, ensemble_size=3, **learner)
        config = TrainConfig(epochs=2, episodes_per_epoch=20, learner=learner)
        run = train_agent(box_train, "U(1,4)", HumanConfig(), config, seed=1, progress=False)
        return [e["fit_steps"] for e in run.epochs]

    assert steps(fit_tolerance=0.0) == [30, 30]
    assert steps(fit_tolerance=10.0, fit_window=5) == [5, 5]
    from av_clpf.errors import InputError

    for bad in ({"fit_tolerance": -1.0}, {"fit_tolerance": float("nan")}, {"fit_window": 0}):
        with pytest.raises(InputError):
            dataclasses.replace(LearnerConfig(), **bad)
