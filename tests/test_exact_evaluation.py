"""Exact evaluation of the capped absorbing chain: a hand-solved chain, and the paper's 10,000
Monte-Carlo episodes inside their 95% CI of the exact value on a bundled map and network."""

from __future__ import annotations

import numpy as np
import pytest

from av_clpf.core.config import DeployConfig
from av_clpf.core.deployment import deployment_policy
from av_clpf.core.domain import Environment
from av_clpf.core.evaluation import exact_evaluation, rollout
from av_clpf.core.mdp import from_dense
from av_clpf.core.metrics import mean_ci95
from av_clpf.experiments.deploying import env_rng
from av_clpf.experiments.domains import EVAL_EPISODES, load_environment


def _coin_chain(max_steps: int) -> Environment:
    """s0 --a--> terminal s1 w.p. 1/2, else back to s0; each step costs reward -1 and violates."""
    t = np.zeros((2, 1, 2))
    t[0, 0] = [0.5, 0.5]
    t[1, 0, 1] = 1.0
    mdp = from_dense(t, -np.ones((2, 1)), terminal=np.array([False, True]))
    return Environment(
        name="coin",
        mdp=mdp,
        feature_dim=1,
        features=lambda s, a: np.zeros((len(s), 1), np.float32),
        constraints=np.array([[True], [False]]),
        intervene=lambda s, rng: s,
        sample_starts=lambda rng, n: np.zeros(n, np.int64),
        max_steps=max_steps,
    )


@pytest.mark.parametrize("cap", [1, 3, 10])
def test_exact_evaluation_of_a_capped_geometric_chain(cap: int) -> None:
    # Steps taken: min(tau, T) with tau ~ Geometric(1/2): E = sum_{t<T} 2^-t = 2 (1 - 2^-T).
    got = exact_evaluation(_coin_chain(cap), np.zeros(2, np.int64), np.array([0, 0, 1]))
    steps = 2.0 * (1.0 - 0.5**cap)
    np.testing.assert_allclose(got["steps_exact"], 2 / 3 * steps)  # one start is the goal
    np.testing.assert_allclose(got["violations_exact"], 2 / 3 * steps)
    np.testing.assert_allclose(got["reward_exact"], -2 / 3 * steps)
    np.testing.assert_allclose(got["success_exact"], 1 - 2 / 3 * 0.5**cap)


@pytest.mark.parametrize(("domain", "scenario"), [("box-pushing", "test1"), ("av", "test1")])
def test_monte_carlo_mean_lies_in_its_ci_of_the_exact_value(domain: str, scenario: str) -> None:
    env = load_environment(domain, scenario)
    policy = deployment_policy(env.mdp, env.constraints.astype(float), DeployConfig())
    played = rollout(env, policy, EVAL_EPISODES, env_rng(0, env.name))
    exact = exact_evaluation(env, policy, played.starts)
    for key, per_episode in (
        ("violations", played.violations),
        ("reward", played.rewards),
        ("steps", played.steps),
    ):
        mean, half = mean_ci95(per_episode)
        assert abs(mean - exact[f"{key}_exact"]) <= half, (key, mean, half, exact[f"{key}_exact"])
    # Arrival is Bernoulli(p): the CI of the exact p (every episode may arrive, a zero sample CI).
    p = exact["success_exact"]
    assert abs(played.success.mean() - p) <= 1.959963984540054 * np.sqrt(p * (1 - p) / EVAL_EPISODES)
    # A pessimistic policy that violates often: still inside the CI, with violations to see.
    nominal = deployment_policy(env.mdp, None, DeployConfig())
    played = rollout(env, nominal, EVAL_EPISODES, env_rng(1, env.name))
    exact = exact_evaluation(env, nominal, played.starts)
    mean, half = mean_ci95(played.violations)
    assert mean > 0 and abs(mean - exact["violations_exact"]) <= half
