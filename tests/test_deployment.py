"""The deployment LMDP on box-pushing maps: arrival whatever C-hat flags, unavoidable violations at
their minimum, the discounted option as the paper states it, and states that cannot arrive."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import gridworld
from av_clpf.core.config import DeployConfig
from av_clpf.core.deployment import deployment_policy
from av_clpf.core.evaluation import minimum_violations, rollout
from av_clpf.core.solvers import goal_reach, ssp_policy_evaluation
from av_clpf.errors import InputError
from av_clpf.experiments.domains import load_environment

TWO_ROOMS = """5
9
xxxxxxxxx
x...x...x
x.......x
x...x...x
xxxxxxxxx
"""
"""Two rooms joined by one door cell, (x, y) = (4, 2): every route between them acts there."""


def _env(tmp_path, text: str, name: str):
    path = tmp_path / f"{name}.map"
    path.write_text(text)
    return gridworld.load_environment(str(path))


CORRIDOR = """5
10
xxxxxxxxxx
x...xx...x
x........x
x...xx...x
xxxxxxxxxx
"""
"""Two rooms joined by a two-cell corridor, (4, 2) and (5, 2)."""


def _door_flags(env, doors=((4, 2),)) -> np.ndarray:
    """A C-hat that flags every action taken in a door cell (one pair per door on every route)."""
    x, y = env.meta.x, env.meta.y
    at_door = np.zeros(env.mdp.num_states, bool)
    for dx, dy in doors:
        at_door |= (x == dx) & (y == dy)
    at_door &= ~env.mdp.terminal
    return np.repeat(at_door[:, None], env.mdp.num_actions, axis=1).astype(np.float64)


def _across(env) -> np.ndarray:
    """Non-terminal states whose robot is left of column 4 and goal right of column 5, or vice versa."""
    x, xg = env.meta.x, env.meta.x_g
    return ((x < 4) & (xg > 5) | (x > 5) & (xg < 4)) & ~env.mdp.terminal


@pytest.mark.parametrize("slack", [0.0, 0.05])
def test_a_flag_on_every_route_is_crossed(tmp_path, slack: float) -> None:
    """Exactly: the policy reaches the goal with probability 1 from every state that can, and crosses
    the flagged door once from the other room (with slack, at most slack per step more)."""
    env = _env(tmp_path, TWO_ROOMS, "rooms")
    flags = _door_flags(env)
    policy = deployment_policy(env.mdp, flags, DeployConfig(slack=slack))
    crossings = -ssp_policy_evaluation(env.mdp, policy, -flags)
    steps = -ssp_policy_evaluation(env.mdp, policy)
    reach = goal_reach(env.mdp).reach
    assert reach[_across(env)].all() and np.isfinite(steps[reach]).all()
    across = _across(env)
    assert (crossings[across] >= 1.0 - 1e-9).all()
    assert (crossings[across] <= 1.0 + slack * steps[across] + 1e-9).all()
    if slack == 0.0:
        np.testing.assert_allclose(crossings[across], 1.0, atol=1e-9)
    flagged = dataclasses.replace(env, constraints=flags.astype(bool))
    played = rollout(flagged, policy, 2000, np.random.default_rng(0))
    assert played.success.all()


def test_the_discounted_objective_as_the_paper_states_it_may_never_arrive(tmp_path) -> None:
    """gamma 0.99 and step cost 0.01: waiting forever costs 1 on o_C, less than two flagged doors,
    so the paper's discounted LMDP stays in its room (issue 10's cause); the SSP one crosses."""
    env = _env(tmp_path, CORRIDOR, "corridor")
    flags = _door_flags(env, ((4, 2), (5, 2)))
    across = _across(env)
    discounted = deployment_policy(env.mdp, flags, DeployConfig(objective="discounted"))
    assert np.isinf(ssp_policy_evaluation(env.mdp, discounted)[across]).all()
    config = DeployConfig()
    ssp = deployment_policy(env.mdp, flags, config)
    steps = -ssp_policy_evaluation(env.mdp, ssp)[across]
    crossings = -ssp_policy_evaluation(env.mdp, ssp, -flags)[across]
    assert np.isfinite(steps).all()
    assert (crossings >= 2.0 - 1e-9).all() and (crossings <= 2.0 + config.slack * steps + 1e-9).all()


def test_unavoidable_rugs_are_crossed_the_fewest_times() -> None:
    """The bundled rug-band room: with slack 0 and no step cost the oracle's expected violations from
    every start equal the shortest-path minimum over the true constraints; with the defaults (which
    trade a little risk for time) they stay within 10% of it."""
    env = load_environment("box-pushing", "unavoidable")
    fewest = minimum_violations(env)
    starts = env.sample_starts(np.random.default_rng(0), 4000)
    assert fewest[starts].mean() > 0.5  # about half the episodes must cross the band (2 rows)
    assert set(np.unique(fewest[starts])) == {0.0, 2.0}
    c = env.constraints.astype(np.float64)
    pure = DeployConfig(slack=0.0, step_cost=0.0)  # strictly violations first
    exact = -ssp_policy_evaluation(env.mdp, deployment_policy(env.mdp, c, pure), -c)
    np.testing.assert_allclose(exact[starts], fewest[starts], atol=1e-9)
    default = -ssp_policy_evaluation(env.mdp, deployment_policy(env.mdp, c, DeployConfig()), -c)
    assert default[starts].mean() <= 1.1 * fewest[starts].mean()
    assert np.isfinite(default[starts]).all()


def test_minimum_violations_by_hand(tmp_path) -> None:
    env = _env(tmp_path, "3\n5\nxxxxx\nx.@.x\nxxxxx\n", "line")
    fewest = minimum_violations(env)
    f = 3  # free cells (1, 1), (2, 1), (3, 1); state = goal * F + robot
    assert fewest[0 * f + 2] == 1.0  # robot right of the rug, goal left: acts once on the rug
    assert fewest[0 * f + 1] == 1.0  # robot on the rug: acting there is the violation
    assert fewest[0 * f + 0] == 0.0  # already at the goal
    assert fewest[2 * f + 0] == 1.0


def test_states_that_cannot_arrive_take_the_discounted_policy(tmp_path) -> None:
    """Goal and robot in separate rooms: no policy arrives, so the discounted policy acts there."""
    env = _env(tmp_path, "4\n7\nxxxxxxx\nx..x..x\nx..x..x\nxxxxxxx\n", "apart")
    reach = goal_reach(env.mdp).reach
    apart = ~reach
    assert apart.any() and not env.mdp.terminal[apart].any()
    c = env.constraints.astype(np.float64)
    ssp = deployment_policy(env.mdp, c, DeployConfig())
    discounted = deployment_policy(env.mdp, c, DeployConfig(objective="discounted"))
    np.testing.assert_array_equal(ssp[apart], discounted[apart])


def test_deploy_config_errors() -> None:
    with pytest.raises(InputError, match="objective"):
        DeployConfig(objective="average")
    with pytest.raises(InputError, match="non-negative"):
        DeployConfig(slack=-0.1)


def test_cautious_deployment_reads_the_members_upper_quantile():
    import pytest

    from av_clpf.core.config import DeployConfig
    from av_clpf.core.deployment import deployed_constraints, weighted_quantile
    from av_clpf.errors import InputError

    members = np.array([[0.1, 0.9, 0.2], [0.6, 0.2, 0.3], [0.3, 0.4, 0.45]])  # [K, n]
    w = np.array([0.5, 0.3, 0.2])
    # column 0 sorted: 0.1 (0.5), 0.3 (0.2), 0.6 (0.3): cumulative 0.5, 0.7, 1.0
    np.testing.assert_allclose(weighted_quantile(members, w, 0.5), [0.1, 0.4, 0.2])
    np.testing.assert_allclose(weighted_quantile(members, w, 0.6), [0.3, 0.9, 0.3])
    np.testing.assert_allclose(weighted_quantile(members, w, 1.0), members.max(axis=0))
    np.testing.assert_allclose(deployed_constraints(members, w, DeployConfig()), w @ members)
    cautious = deployed_constraints(members, w, DeployConfig(caution="quantile", caution_quantile=0.9))
    np.testing.assert_allclose(cautious, [0.6, 0.9, 0.45])
    # flagged at mu = 0.5: the mean flags pair 1 only (0.35, 0.55, 0.28), the quantile pairs 0 and 1
    assert ((w @ members) > 0.5).tolist() == [False, True, False]
    assert (cautious > 0.5).tolist() == [True, True, False]
    with pytest.raises(InputError, match="caution_quantile"):
        DeployConfig(caution="quantile", caution_quantile=0.0)
    with pytest.raises(InputError, match="unknown deployment caution"):
        DeployConfig(caution="max")
