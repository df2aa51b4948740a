"""SUMO closed loop (``av_clpf.worlds.sumo_loop``, ``av-clpf sumo-eval``): short smoke runs."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from av_clpf.core.solvers import solve
from av_clpf.road import load_environment
from av_clpf.road.actions import Modulation, action_index
from av_clpf.road.mdp import canonical_direction
from av_clpf.scenarios import scenarios_root
from av_clpf.worlds.driving import DecisionLoop, LoopConfig
from av_clpf.worlds.grounding import Grounding
from av_clpf.worlds.sumo_loop import (
    JamDetector,
    SumoLoopConfig,
    SumoWorld,
    junction_view,
    summarize,
    sumo_blocks,
    sumo_rollouts,
)

ROOT = Path(__file__).resolve().parents[1]
FAST = SumoLoopConfig(warmup=20.0, traffic_chunk=300.0)
"""A short warm-up and small traffic chunks keep each simulation start to a few seconds."""
KEYS = (
    "violations violations_ci95 c1 c2 reward reward_ci95 success collisions emergency_brakes "
    "travel_time steps episodes"
).split()


@pytest.fixture(scope="module")
def train_env():
    return load_environment("train")


@pytest.fixture(scope="module")
def nominal(train_env):
    return solve(train_env.mdp).policy


def test_rollouts_keys_finite_and_deterministic(train_env, nominal):
    a = sumo_rollouts(train_env, nominal, episodes=2, seed=3, config=FAST)
    b = sumo_rollouts(train_env, nominal, episodes=2, seed=3, config=FAST)
    assert set(KEYS) <= set(a)
    assert a["episodes"] == 2
    for k in KEYS:
        if k != "travel_time" or a["success"] > 0:
            assert math.isfinite(a[k]), k
    assert a["reward"] == -a["steps"] * train_env.meta.config.decision_period
    assert a == b


def _ego_fast(approach: int) -> bool:
    """A scripted obstruction: the junction ahead appears obstructed while the ego drives fast
    (above the crawl level), so it never holds a stopped ego at its start."""
    import libsumo

    ego = next(v for v in libsumo.vehicle.getIDList() if v.startswith("ego"))
    return libsumo.vehicle.getSpeed(ego) > 5.0


def _scripted(env, policy, obstructed, episodes: int = 2):
    """Run the closed loop with the junction's obstruction scripted (None: measured)."""
    g = Grounding(env)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as folder:
        world = SumoWorld(env, g, FAST, 0, Path(folder))
        if obstructed is not None:
            world.obstructed = obstructed
        loop = DecisionLoop(world, g)
        world.start()
        try:
            results = [loop.episode(policy, rng, env.max_steps) for _ in range(episodes)]
        finally:
            world.close()
    return results


def test_high_speed_into_obstructed_zone_counts_c1(train_env, nominal):
    # The nominal (ignorant) policy keeps its speed through a near zone that appears obstructed.
    forced = _scripted(train_env, nominal, obstructed=_ego_fast)
    assert sum(e.c1 for e in forced) > 0
    assert all(e.success for e in forced)
    clear = _scripted(train_env, nominal, obstructed=lambda approach: False)
    assert sum(e.c1 for e in clear) == 0


def test_hard_brake_at_stop_line_counts_c2(train_env, nominal):
    # Script a hard brake wherever the ego reaches the stop line at top speed.
    env, policy = train_env, nominal.copy()
    layout = env.meta.layout
    goal, e, o, pr, s, x = layout.decode(np.arange(env.mdp.num_states))
    canon = canonical_direction(env.meta.graph.movements)[e]
    hard = action_index(canon, Modulation.HARD_BRAKE)
    where = (x == layout.num_positions - 1) & (s == layout.num_speeds - 1) & ~env.mdp.terminal
    where &= env.mdp.action_mask[np.arange(len(hard)), hard]
    assert where.any()
    policy[where] = hard[where]
    braked = _scripted(env, policy, obstructed=lambda approach: False, episodes=3)
    assert sum(e.c2 for e in braked) > 0
    assert sum(e.c2 for e in _scripted(env, nominal, obstructed=lambda approach: False, episodes=3)) < sum(
        e.c2 for e in braked
    )


def test_an_episode_draws_only_its_trip(train_env, nominal):
    """sumo_blocks finds each simulation's trip-stream state by drawing the trips before it; that
    holds while a trip is all an episode draws from the stream."""
    g = Grounding(train_env)
    rng = np.random.default_rng(7)
    expected = np.random.default_rng(7)
    with tempfile.TemporaryDirectory() as folder:
        world = SumoWorld(train_env, g, FAST, 0, Path(folder))
        loop = DecisionLoop(world, g)
        world.start()
        try:
            for _ in range(2):
                assert loop.episode(nominal, rng, train_env.max_steps).steps > 0
                g.sample_trip(expected)
                assert rng.bit_generator.state == expected.bit_generator.state
        finally:
            world.close()
    blocks = sumo_blocks(train_env, episodes=5, seed=3, config=replace(FAST, episodes_per_simulation=2))
    assert [(b.index, b.first, b.count) for b in blocks] == [(0, 0, 2), (1, 2, 2), (2, 4, 1)]
    stream = np.random.default_rng([3, 5])
    for b in blocks:
        assert b.trips == stream.bit_generator.state
        for _ in range(b.count):
            g.sample_trip(stream)


def test_a_gridlock_reruns_the_episode_in_a_fresh_simulation(train_env, nominal, monkeypatch):
    """A gridlock (scripted: the first look 2 s into the episode) ends the simulation; the
    episode in progress is re-run with the same trip in a fresh one, so nothing is dropped.
    (Episodes of 6 decisions keep it short.)"""
    from av_clpf.worlds import sumo_loop

    env = replace(train_env, max_steps=6)
    config = replace(FAST, episodes_per_simulation=1, jam_check=1.0)
    block = sumo_blocks(env, episodes=1, seed=3, config=config)[0]
    trips: list[str] = []
    sample = Grounding.sample_trip

    def recorded(self, rng):
        trips.append(str(rng.bit_generator.state))
        return sample(self, rng)

    fired = []

    def update(self, now, vehicles, standing):
        if not fired and now >= config.warmup + 2.0:
            fired.append(now)
            return True
        return False

    monkeypatch.setattr(sumo_loop.JamDetector, "update", update)
    monkeypatch.setattr(Grounding, "sample_trip", recorded)
    out = sumo_loop.sumo_block(env, nominal, block, seed=3, config=config)
    assert len(fired) == 1 and len(out) == 1 and out[0].rerun and out[0].tally.steps > 0
    assert len(trips) == 2 and trips[0] == trips[1]  # the same trip, drawn again


def test_junction_view_sees_foes(train_env):
    g = Grounding(train_env)
    views = [junction_view(g, k) for k in range(g.graph.num_approaches)]
    assert any(v.foe_approach for v in views) and any(v.foe_internal for v in views)
    assert all(lane.startswith(":") for v in views for lane in v.foe_internal)


def test_jam_detector_on_synthetic_looks():
    """Jammed only when the standing share stays at or above the threshold for the whole
    duration; one look below it (traffic lights turning green) starts the clock again."""
    jam = JamDetector(share=0.5, duration=100.0)
    # a signal cycle: queues build up past half the vehicles, then drain
    cycle = [(40, 10), (40, 22), (40, 30), (40, 5)]
    for k in range(20):
        vehicles, standing = cycle[k % 4]
        assert not jam.update(10.0 * k, vehicles, standing)
    assert jam.since is None  # the last look was below the share
    assert not jam.update(200.0, 0, 0)  # an empty network is not jammed
    # a gridlock: 79 of 103 standing from t = 300 s
    for t in range(300, 400, 10):
        assert not jam.update(float(t), 103, 79)
    assert jam.since == 300.0
    assert jam.update(400.0, 103, 79)
    assert jam.update(410.0, 110, 55)  # exactly the share still counts
    assert not jam.update(420.0, 110, 54)
    assert not JamDetector(share=0.5, duration=math.inf).update(1e9, 10, 10)


def test_summarize_empty_travel_time_is_nan():
    assert math.isnan(summarize([], 1.0)["travel_time"])


def test_config_rejects_bad_values():
    with pytest.raises(ValueError):
        SumoLoopConfig(step_length=0)
    for bad in ({"jam_share": 0.0}, {"jam_share": 1.5}, {"jam_time": 0.0}, {"jam_time": -1.0}):
        with pytest.raises(ValueError):
            SumoLoopConfig(**bad)
    for bad in ({"jam_check": 0.0}, {"jam_check": math.inf}, {"jam_share": math.nan}):
        with pytest.raises(ValueError):
            SumoLoopConfig(**bad)
    assert SumoLoopConfig(jam_time=math.inf).jam_time == math.inf  # the rule off
    with pytest.raises(ValueError):
        LoopConfig(plan_depth=0)


# -- the CLI ---------------------------------------------------------------------------------------


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(
        [sys.executable, "-m", "av_clpf", *args], capture_output=True, text=True, cwd=cwd, env=env
    )


@pytest.fixture(scope="module")
def av_run(tmp_path_factory, cli_inline) -> Path:
    out = tmp_path_factory.mktemp("runs") / "ignorant"
    # In this process (no SUMO: an MDP run); the sumo-eval below is a subprocess, as a user runs it.
    done = cli_inline("train", "--domain", "av", "--agent", "ignorant", "--epochs", "0", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return out


def test_cli_sumo_eval_smoke(av_run, tmp_path):
    out = tmp_path / "out.json"
    done = _cli("sumo-eval", str(av_run), "--episodes", "1", "--json", str(out), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert set(KEYS) <= set(result) and result["episodes"] == 1 and result["env"] == "train"
    assert "(SUMO)" in done.stdout


def test_cli_bad_input_exits_2_with_one_line(av_run, tmp_path, cli_inline):
    # In this process (main()): a subprocess per refusal was seconds of torch import each;
    # test_cli_sumo_eval_smoke runs `python -m av_clpf sumo-eval` itself.
    bp_run = tmp_path / "bp"
    done = cli_inline(
        "train",
        "--domain",
        "box-pushing",
        "--agent",
        "ignorant",
        "--epochs",
        "0",
        "--out",
        str(bp_run),
        cwd=ROOT,
    )
    assert done.returncode == 0, done.stderr
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    cases = {
        "no such run directory": [str(tmp_path / "missing")],
        "box-pushing run": [str(bp_run)],
        "a scenario of the box-pushing domain": [
            str(av_run),
            "--scenario",
            str(scenarios_root() / "box-pushing" / "train.map"),
        ],
        "cannot write": [str(av_run), "--json", str(blocker / "out.json")],
    }
    for needle, args in cases.items():
        done = cli_inline("sumo-eval", *args, "--episodes", "1", cwd=tmp_path)
        assert done.returncode == 2, (needle, done.stderr)
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (needle, done.stderr)
        assert "Traceback" not in done.stderr


def test_an_unregulated_junction_has_no_foes():
    """netgenerate makes the centre of a many-armed spider ``unregulated``: no request table,
    which sumolib's areFoes answers with a KeyError; SUMO lets nobody yield there."""
    from av_clpf.worlds.sumo_loop import _are_foes

    class Node:
        def __init__(self, foes):
            self._foes = foes

        def areFoes(self, i, j):  # sumolib's Node.areFoes
            return self._foes[i][len(self._foes[i]) - j - 1] == "1"

    assert not _are_foes(Node({}), 0, 1)
    assert _are_foes(Node({0: "10"}), 0, 1) and not _are_foes(Node({0: "10"}), 0, 0)
