"""The tabular side of ``av-clpf fidelity`` and deploying runs (load_deployment)."""

from __future__ import annotations

import numpy as np
import pytest

from av_clpf.core.config import DeployConfig, HumanConfig, TrainConfig
from av_clpf.core.training import TrainResult
from av_clpf.errors import InputError
from av_clpf.experiments.deploying import load_deployment
from av_clpf.experiments.runs import RunSpec, save_run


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


def test_highway_episodes_do_not_depend_on_the_split():
    """Each highway-env episode has its own stream: any split over tasks gives the same episodes."""
    from av_clpf.core.deployment import deployment_policy
    from av_clpf.experiments.domains import load_environment
    from av_clpf.worlds.replay import highway_tallies

    env = load_environment("av", "crossing")
    policy = deployment_policy(env.mdp, None, DeployConfig())
    whole = highway_tallies(env, policy, range(3), seed=4)
    parts = highway_tallies(env, policy, [2], seed=4) + highway_tallies(env, policy, [0, 1], seed=4)
    assert [repr(t) for t in whole] == [repr(t) for t in parts[1:] + parts[:1]]
    assert len({repr(t) for t in whole}) > 1  # the episodes differ from one another


def test_stopwatch_counts_only_while_profiling():
    import time

    from av_clpf.worlds.timing import WATCH, profiling

    WATCH.add("observe", time.perf_counter() - 1.0)
    assert "observe" not in WATCH.seconds
    with profiling() as outer:
        WATCH.add("observe", time.perf_counter() - 1.0)
        with profiling() as inner:
            WATCH.add("stepping", time.perf_counter() - 2.0)
        WATCH.add("observe", time.perf_counter() - 1.0)
    assert set(inner) == {"stepping"} and inner["stepping"] >= 2.0
    assert set(outer) == {"observe"} and outer["observe"] >= 2.0
    assert not WATCH.on


def test_profile_block_and_table():
    from av_clpf.experiments.fidelity import format_profile, profile_block

    block = profile_block({"stepping": 2.0, "startup": 1.0}, 4.5)
    assert list(block) == ["startup", "stepping", "other", "total"]
    assert block["other"] == 1.5 and block["total"] == 4.5
    text = format_profile({"sumo": block, "tabular": profile_block({}, 0.5), "wall": 3.0, "workers": 2})
    assert "| stepping | — | 2.00 |" in text and "| total | 0.50 | 4.50 |" in text
    assert text.endswith("wall 3.00 s, 2 worker(s)")


def test_cli_fidelity_on_two_workers(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    run = _baseline_run(tmp_path / "run", "av")
    out = tmp_path / "out.json"
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, "-m", "av_clpf", "fidelity", str(run), "--scenario", "crossing", "--episodes", "2"]
        + ["--tabular-episodes", "50", "--workers", "2", "--profile", "--json", str(out)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=dict(os.environ, PYTHONPATH=str(root)),
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert set(result["worlds"]) == {"tabular", "highway-env", "sumo"}
    assert set(result["models"]) == {"highway-env", "sumo"}  # each world's calibrated model predicts it
    assert result["models"]["sumo"]["episodes"] == 50
    assert result["worlds"]["highway-env"]["episodes"] == 2 and result["worlds"]["sumo"]["episodes"] == 2
    profile = result["profile"]
    assert profile["workers"] == 2 and profile["wall"] > 0 and profile["preload"] > 0  # workers loaded early
    assert profile["sumo"]["stepping"] > 0 and profile["highway-env"]["motion"] > 0
    assert "| phase [s] |" in done.stdout
