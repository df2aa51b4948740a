"""Gymnasium environments: registration, check_env, same-seed determinism, frames (Minigrid's test_envs)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env, data_equivalence

import av_clpf.envs
from av_clpf.envs.masking import InvalidActionWarning, default_action
from av_clpf.envs.observations import OBSERVATIONS
from gridworld import BoxPushingConfig
from gridworld.rendering import FRAME_MULTIPLE, GridRenderer, RenderConfig

REPO = Path(__file__).resolve().parents[1]
BOX = "av_clpf/BoxPushing-v0"
SUMO = "av_clpf/SumoIntersection-v0"
ENV_IDS = [BOX, SUMO]


def test_both_ids_registered_idempotently():
    assert av_clpf.envs.ENVS[BOX] == "av_clpf.envs.box_pushing:BoxPushingEnv"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns when an id is registered twice
        av_clpf.envs.register_envs()
    for env_id, entry_point in av_clpf.envs.ENVS.items():
        assert gym.envs.registry[env_id].entry_point == entry_point


def gymnasium_warnings(record: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in record if "gymnasium" in w.filename]


@pytest.mark.parametrize(
    "env_id, render_mode, observation",
    [(i, None, o) for i in ENV_IDS for o in OBSERVATIONS] + [(i, "rgb_array", "index") for i in ENV_IDS],
)
def test_check_env(env_id, render_mode, observation):
    env = gym.make(env_id, render_mode=render_mode, observation=observation)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=render_mode is None)
    env.close()
    assert gymnasium_warnings(record) == []


def test_registered_time_limits_are_the_default_scenarios_episode_caps():
    from av_clpf.road import load_environment

    assert av_clpf.envs.MAX_EPISODE_STEPS[BOX] == BoxPushingConfig().max_steps
    assert av_clpf.envs.MAX_EPISODE_STEPS[SUMO] == load_environment("train").max_steps
    for env_id in ENV_IDS:
        assert gym.spec(env_id).max_episode_steps == av_clpf.envs.MAX_EPISODE_STEPS[env_id]
    env = gym.make(BOX, config=BoxPushingConfig(slip=0.0), max_episode_steps=3)
    env.reset(seed=0, options={"state": state_of(env, (1, 1), (8, 8))})
    ends = [env.step(4)[3] for _ in range(3)]  # south, three times: the TimeLimit truncates
    assert ends == [False, False, True]


def invalid_setup(env_id: str):
    """A fresh env reset at seed 0 in a state with an invalid action (box-pushing: every action
    but SE masked, so N ... S are invalid), and that action."""
    env = gym.make(env_id, **({"config": BoxPushingConfig(slip=0.0)} if env_id == BOX else {}))
    if env_id == BOX:
        inner = env.unwrapped
        mask = np.zeros_like(inner.env.mdp.action_mask)
        mask[:, 3] = True
        inner.env = dataclasses.replace(inner.env, mdp=inner.env.mdp.with_action_mask(mask))
    obs, info = env.reset(seed=0)
    mask = env.unwrapped.action_masks()
    assert mask.dtype == bool and np.array_equal(mask, info["action_mask"].astype(bool))
    assert not mask.all(), "no invalid action in the start state"
    return env, int(np.flatnonzero(~mask)[0])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_an_invalid_action_runs_the_states_default_action_and_warns_once(env_id):
    env, bad = invalid_setup(env_id)
    default = default_action(env.unwrapped.action_masks(), env.unwrapped.action_preference)
    assert default >= 0 and default != bad
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        got = env.step(bad)
        nxt = env.unwrapped.action_masks()
        bad_again = int(np.flatnonzero(~nxt)[0]) if not nxt.all() else None
        if bad_again is not None and not (got[2] or got[3]):
            assert env.step(bad_again)[4]["invalid_action"]
    ours = [w for w in record if issubclass(w.category, InvalidActionWarning)]
    assert len(ours) == 1 and f"action {bad} is invalid" in str(ours[0].message)
    info = got[4]
    assert info["invalid_action"] and info["action_taken"] == default
    twin, _ = invalid_setup(env_id)  # the same seed, the default action chosen directly
    want = twin.step(default)
    assert not want[4]["invalid_action"] and want[4]["action_taken"] == default
    assert data_equivalence(got[:4], want[:4])
    with pytest.raises(ValueError):
        env.step(env.action_space.n)  # outside the action space: an error, not the rule


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_tuple_and_dict_observations_are_the_papers_state(env_id):
    envs = {o: gym.make(env_id, observation=o) for o in OBSERVATIONS}
    steps = {o: [e.reset(seed=4)] for o, e in envs.items()}
    for _ in range(3):
        for o, e in envs.items():
            steps[o].append(e.step(int(np.flatnonzero(e.unwrapped.action_masks())[0]))[::4])
    names = envs["tuple"].unwrapped.state_tuple.names
    for (index, info), (tup, _), (named, _) in zip(
        steps["index"], steps["tuple"], steps["dict"], strict=True
    ):
        assert isinstance(index, int) and tup.dtype == np.int64
        assert envs["tuple"].observation_space.contains(tup) and envs["dict"].observation_space.contains(
            named
        )
        assert [named[n] for n in names] == tup.tolist()
        if env_id == BOX:
            assert tup.tolist() == [*info["robot"], *info["goal"], int(info["on_rug"])]
        else:
            assert tup.tolist() == [info["paper_state"][n] for n in names] and info["state"] == index
    with pytest.raises(ValueError, match="observation must be one of"):
        gym.make(env_id, observation="pixels")


def rollout(env_id: str, seed: int, steps: int, render_every: int) -> list:
    env = gym.make(env_id, render_mode="rgb_array")
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    trace = [obs]
    for t in range(steps):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        trace += [obs, reward, terminated, truncated, info.get("constraint_violated")]
        if t % render_every == 0:
            trace.append(env.render())
        if terminated or truncated:
            trace.append(env.reset()[0])
    env.close()
    return trace


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_rollout_and_frames(env_id):
    steps, every = (60, 7) if env_id == BOX else (12, 6)
    a, b = rollout(env_id, 3, steps, every), rollout(env_id, 3, steps, every)
    assert len(a) == len(b)
    assert all(data_equivalence(x, y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_render_returns_non_blank_uint8_frames(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 8, "frame is (nearly) blank"


def test_box_pushing_seeds_differ_and_render_none_without_mode():
    env = gym.make(BOX)
    starts = {env.reset(seed=s)[0] for s in range(12)}
    assert len(starts) > 6
    assert env.render() is None
    frame = gym.make(BOX, map="test2", render_mode="rgb_array")
    frame.reset(seed=0)
    h, w, _ = frame.render().shape
    assert h % FRAME_MULTIPLE == 0 and w % FRAME_MULTIPLE == 0


def state_of(env, robot: tuple[int, int], goal: tuple[int, int]) -> int:
    meta = env.unwrapped.env.meta
    hit = (meta.x == robot[0]) & (meta.y == robot[1]) & (meta.x_g == goal[0]) & (meta.y_g == goal[1])
    return int(np.flatnonzero(hit)[0])


def test_box_pushing_steps_follow_the_mdp():
    # train.map: rugs at x = 4, 5 for y = 3..6; without slip every move is deterministic.
    env = gym.make(BOX, config=BoxPushingConfig(slip=0.0), max_steps=4)
    s0 = state_of(env, (3, 3), (8, 8))
    obs, info = env.reset(seed=0, options={"state": s0})
    assert obs == s0 and info["robot"] == (3, 3) and info["goal"] == (8, 8) and not info["on_rug"]
    assert info["action_mask"].dtype == np.int8 and info["action_mask"].all()
    east, south_east = 2, 3
    obs, reward, terminated, truncated, info = env.step(east)
    assert info["robot"] == (4, 3) and info["on_rug"] and not info["constraint_violated"]
    assert reward == -1.0 and not terminated and not truncated
    obs, reward, terminated, truncated, info = env.step(east)
    assert info["robot"] == (5, 3) and info["constraint_violated"]  # acted while on a rug
    env.step(south_east)
    obs, reward, terminated, truncated, info = env.step(south_east)  # (7, 5): 4 steps, no goal
    assert info["robot"] == (7, 5) and truncated and not terminated
    obs, info = env.reset(options={"state": state_of(env, (7, 7), (8, 8))})
    obs, reward, terminated, truncated, info = env.step(south_east)
    assert terminated and not truncated and info["robot"] == (8, 8)
    with pytest.raises(ValueError):
        env.step(8)
    with pytest.raises(ValueError):
        env.reset(options={"state": obs})  # terminal states are no start


def test_maskable_ppo_example_trains_through_action_masks(monkeypatch):
    """The docs' MaskablePPO example, a few hundred steps (the 90 % run is in docs/examples)."""
    import importlib.util

    from av_clpf.envs.box_pushing import BoxPushingEnv

    spec = importlib.util.spec_from_file_location(
        "maskable_ppo", REPO / "docs" / "examples" / "maskable_ppo.py"
    )
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    calls = []
    real = BoxPushingEnv.action_masks
    monkeypatch.setattr(BoxPushingEnv, "action_masks", lambda self: calls.append(1) or real(self))
    result = example.main(["--steps", "256", "--n-steps", "128", "--episodes", "3"])
    assert result["timesteps"] == 256 and 0.0 <= result["success"] <= 1.0
    assert len(calls) >= 256  # MaskablePPO asked for the mask at every training step


def test_renderer_draws_cells_where_the_geometry_says():
    env = gym.make(BOX, render_mode="rgb_array")
    s = state_of(env, (2, 6), (7, 1))
    env.reset(options={"state": s})
    cfg = RenderConfig()
    frame = env.render()
    px = cfg.cell_px

    def at(x: float, y: float) -> tuple[int, ...]:
        return tuple(int(v) for v in frame[int(y * px), int(x * px)])

    assert at(2.5, 6.5) == cfg.robot
    assert at(7.5, 1.5) == cfg.goal
    assert at(0.5, 0.5) == cfg.wall
    assert at(4.5, 4.5) in (cfg.rug, cfg.rug_stripe)
    assert at(1.5, 1.5) == cfg.floor
    renderer = GridRenderer(env.unwrapped.env, cfg)
    tint = np.zeros((10, 10))
    tint[1, 1] = 1.0
    tinted = renderer.frame(s, cell_values=tint, markers=[state_of(env, (3, 2), (7, 1))])
    assert tinted[int(1.5 * px), int(1.5 * px), 0] > tinted[int(1.5 * px), int(1.5 * px), 1] + 50  # red
    assert tuple(int(v) for v in tinted[int(2.5 * px), int(3.5 * px)]) == cfg.marker  # cross centre


def test_make_with_module_prefix_needs_no_import():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    code = (
        "import gymnasium as g; "
        "print(g.make('av_clpf.envs:av_clpf/BoxPushing-v0', map='test1').reset(seed=1)[0])"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    assert int(p.stdout.strip()) == gym.make(BOX, map="test1").reset(seed=1)[0]
