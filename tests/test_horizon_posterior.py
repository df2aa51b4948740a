"""The ensemble's posterior over the human's horizon (eqs. 5, 15) concentrates on the true h."""

from __future__ import annotations

import numpy as np
import pytest

import gridworld
from av_clpf.core.config import HumanConfig, LearnerConfig, TrainConfig
from av_clpf.core.ensemble import group_posterior, member_horizons, member_weights
from av_clpf.core.priors import parse_prior
from av_clpf.core.training import train_agent

SMALL_MAP = """7
7
xxxxxxx
x.....x
x..@..x
x..@..x
x..@..x
x.....x
xxxxxxx
"""


@pytest.mark.parametrize("true_h", [2, 4])
def test_posterior_concentrates_next_to_the_true_horizon(tmp_path, true_h):
    """The posterior leaves the prior U(1,5) (0.6 within one of h) for the true h and its
    neighbours. Whether its mode is h itself varies by seed on this small map (h = 1 and 2 are
    hard to tell apart): seeds 0-11 find the true h 11 of 12 times at h = 2 and at h = 4, with
    at least 0.99 within one of h on every seed (docs/limits.md)."""
    path = tmp_path / "small.map"
    path.write_text(SMALL_MAP)
    env = gridworld.load_environment(path, human_horizon=true_h)
    human = HumanConfig(horizon=f"H={true_h}")
    # The learner's observer is the human's (eps 0.1): a well-specified model. With the default
    # pi-only occupancy (observer_eps 0) the posterior is biased toward shorter horizons
    # (docs/limits.md).
    learner = LearnerConfig(steps_per_epoch=40, observer_eps=0.1)
    config = TrainConfig(epochs=10, episodes_per_epoch=100, learner=learner)
    result = train_agent(env, "U(1,5)", human, config, seed=0, progress=False)
    post = result.epochs[-1]["horizon_posterior"]
    assert set(post) == {"1", "2", "3", "4", "5"}
    assert sum(p for h, p in post.items() if abs(int(h) - true_h) <= 1) > 0.99
    far = np.abs(result.ensemble.horizons - true_h) > 1
    assert result.ensemble.weights[far].sum() < 0.01


def test_member_horizons_cover_the_prior_support():
    cfg = LearnerConfig()
    h, mass = member_horizons(parse_prior("U(1,6)"), cfg)
    assert sorted(set(h.tolist())) == [1, 2, 3, 4, 5, 6]  # h = 4, the AV human's, is a member
    np.testing.assert_allclose(mass.sum(), 1.0)
    h, mass = member_horizons(parse_prior("tN(4,0.5)"), cfg)
    assert sorted(set(h.tolist())) == [3, 4, 5]  # h = 2 and 6 hold under 1% of the prior
    assert mass[h == 4].sum() > mass[h == 3].sum()
    h, _ = member_horizons(parse_prior("U(1,6)"), LearnerConfig(horizons="quantiles"))
    assert sorted(set(h.tolist())) == [1, 2, 3, 5, 6]  # the paper's sampling can miss 4


def test_posterior_is_bayes_rule_over_horizon_groups():
    # Two horizons, two replicates each; replicates of h = 2 explain the data better.
    log_lik = np.array([-10.0, -12.0, -5.0, -5.0])
    prior = np.array([0.4, 0.4, 0.1, 0.1])
    labels, post = group_posterior(log_lik, prior, np.array([1, 1, 2, 2]))
    lik1 = 0.8 * np.mean(np.exp([-10.0, -12.0]))
    lik2 = 0.2 * np.exp(-5.0)
    np.testing.assert_allclose(post, [lik1, lik2] / (lik1 + lik2))
    probs = np.full((4, 1), 0.5)
    w = member_weights(probs, np.ones(1), np.zeros(1), "posterior", 1.0, prior, np.array([1, 1, 2, 2]))
    np.testing.assert_allclose(w, [0.4, 0.4, 0.1, 0.1])  # equal likelihoods: the prior, per replicate
