"""The tabular side of ``av-clpf fidelity`` and deploying runs (load_deployment)."""

from __future__ import annotations

import numpy as np
import pytest

from av_clpf.core.config import DeployConfig, HumanConfig, TrainConfig
from av_clpf.core.training import TrainResult
from av_clpf.errors import InputError
from av_clpf.experiments.runs import RunSpec, save_run
from av_clpf.experiments.study import load_deployment


@pytest.fixture(scope="module")
def av_test1():
    from av_clpf.experiments.domains import load_environment

    return load_environment("av", "test1")


def _baseline_run(path, domain: str, agent: str = "ignorant"):
    spec = RunSpec(domain, "train", agent, 0, HumanConfig(), TrainConfig(epochs=0), DeployConfig())
    save_run(path, spec, TrainResult(agent=agent, ensemble=None))
    return path


def test_constraint_parts_split_c(av_test1):
    from av_clpf.experiments.fidelity import tabular_parts
    from av_clpf.road.actions import Modulation, modulation_of

    c1, c2 = tabular_parts(av_test1)
    assert np.array_equal(c1 | c2, av_test1.constraints)
    assert c1.sum() > 0 and c2.sum() > 0
    s, a = np.nonzero(c2)
    x = av_test1.meta.layout.decode(s)[5]
    assert (modulation_of(a) == Modulation.HARD_BRAKE).all() and (
        x == av_test1.meta.layout.num_positions - 1
    ).all()
    s, a = np.nonzero(c1)
    assert (av_test1.meta.layout.decode(s)[2] == 1).all()  # constraint 1 needs o = 1


def test_tabular_rollouts_split_adds_up(av_test1):
    from av_clpf.core.deployment import deployment_policy
    from av_clpf.experiments.fidelity import tabular_rollouts

    policy = deployment_policy(av_test1.mdp, None, DeployConfig())  # ignorant: violates both
    out = tabular_rollouts(av_test1, policy, episodes=2000, seed=0)
    assert out["c1"] > 0 and out["c2"] > 0
    assert max(out["c1"], out["c2"]) <= out["violations"] <= out["c1"] + out["c2"] + 1e-12
    assert out == tabular_rollouts(av_test1, policy, episodes=2000, seed=0)


def test_load_deployment_defaults_to_training_scenario(tmp_path):
    dep = load_deployment(_baseline_run(tmp_path / "run", "av"))
    assert dep.env.name == "train" and dep.c_hat is None
    valid = dep.env.mdp.action_mask[np.arange(len(dep.policy)), dep.policy]
    assert valid[~dep.env.mdp.terminal].all()


@pytest.mark.parametrize(
    "domain, scenario, need, message",
    [
        ("box-pushing", None, "av", "a box-pushing run"),
        ("av", "test1.map", None, "a scenario of the box-pushing domain"),
        ("av", "nosuch", None, "unknown av scenario"),
    ],
)
def test_load_deployment_bad_input(tmp_path, domain, scenario, need, message):
    run = _baseline_run(tmp_path / "run", domain)
    if scenario and scenario.endswith(".map"):
        scenario = str(tmp_path / scenario)
        (tmp_path / "test1.map").write_text("#####\n")
    with pytest.raises(InputError, match=message):
        load_deployment(run, scenario, domain=need)


def test_load_deployment_foreign_dir(tmp_path):
    (tmp_path / "x").mkdir()
    with pytest.raises(InputError, match="not a complete av-clpf run"):
        load_deployment(tmp_path / "x")
