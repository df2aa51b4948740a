"""``av-clpf render``: box-pushing videos of a deployed run, their frames, and bad input."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from av_clpf.cli import main
from av_clpf.commands.render import render_run
from av_clpf.core.config import DeployConfig, HumanConfig
from av_clpf.core.deployment import deployment_policy
from av_clpf.core.evaluation import rollout
from av_clpf.core.training import train_agent
from av_clpf.experiments.deploying import agent_constraints, env_rng
from av_clpf.experiments.domains import load_environment
from av_clpf.experiments.runs import RunSpec, load_run, save_run
from av_clpf.scenarios import scenarios_root
from av_clpf.video import MACRO_BLOCK
from gridworld.replay import HOLD_SECONDS, deployment_frames

REPO = Path(__file__).resolve().parents[1]
AGENT = "U(1,4)"


def train_run(run_dir: Path, agent: str, config) -> Path:
    human = HumanConfig()
    env = load_environment("box-pushing", "train", human=human)
    result = train_agent(env, agent, human, config, 1, progress=False)
    save_run(run_dir, RunSpec("box-pushing", "train", agent, 1, human, config, DeployConfig()), result)
    return run_dir


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, tiny_train_config) -> Path:
    return train_run(tmp_path_factory.mktemp("render") / "run", AGENT, tiny_train_config)


@pytest.fixture(scope="module")
def deployed(run_dir):
    spec, ensemble, _ = load_run(run_dir)
    env = load_environment(spec.domain, "test1", human=spec.human)
    c_hat = agent_constraints(spec.agent, ensemble, env)
    return spec, env, c_hat, deployment_policy(env.mdp, c_hat, spec.deploy)


def frames_of(deployed, episodes: int, seed: int, fps: float = 4.0) -> list[np.ndarray]:
    spec, env, c_hat, policy = deployed
    return list(
        deployment_frames(
            env,
            spec.agent,
            c_hat,
            policy,
            spec.human,
            episodes=episodes,
            rng=env_rng(seed, env.name),
            fps=fps,
            mu=spec.deploy.threshold,
        )
    )


def test_cli_writes_a_playable_mp4(run_dir, tmp_path):
    import imageio.v2 as imageio

    out = tmp_path / "video" / "bp.mp4"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    p = subprocess.run(
        [sys.executable, "-m", "av_clpf", "render", str(run_dir), "--out", str(out), "--episodes", "1"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    assert f"to {out}" in p.stdout and " on train," in p.stdout  # the run's own scenario by default
    printed = int(p.stdout.split("wrote ")[1].split(" frames")[0])
    with imageio.get_reader(out) as reader:
        meta = reader.get_meta_data()
        frames = list(reader.iter_data())  # len(reader) is inf for ffmpeg
    assert meta["codec"] == "h264" and meta["fps"] == 4.0
    assert len(frames) == printed > 0
    h, w, _ = frames[0].shape
    assert h % MACRO_BLOCK == 0 and w % MACRO_BLOCK == 0
    assert all(f.std() > 10 for f in frames), "blank frame"


def test_episodes_are_those_evaluate_scores(deployed):
    _, env, _, policy = deployed
    traj = rollout(env, policy, 25, env_rng(4, env.name), record=True)
    ref = rollout(env, policy, 25, env_rng(4, env.name))
    assert [len(a) for a in traj.actions] == ref.steps.tolist()
    viol = [env.constraints[s[:-1], a].sum() for s, a in zip(traj.states, traj.actions, strict=True)]
    assert viol == ref.violations.tolist()
    assert [bool(env.mdp.terminal[s[-1]]) for s in traj.states] == ref.success.tolist()


def test_same_seed_same_frames(deployed):
    a, b, c = frames_of(deployed, 2, 5), frames_of(deployed, 2, 5), frames_of(deployed, 2, 6)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert len(a) != len(c) or any(not np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_one_frame_per_step_and_a_held_last_frame(deployed):
    _, env, _, policy = deployed
    fps = 6.0
    frames = frames_of(deployed, 3, 2, fps)
    traj = rollout(env, policy, 3, env_rng(2, env.name), record=True)
    hold = round(HOLD_SECONDS * fps)
    assert len(frames) == sum(len(a) + hold for a in traj.actions)
    assert np.array_equal(frames[-1], frames[-hold]) and frames[0].dtype == np.uint8


def test_gif_of_an_ignorant_run(tmp_path, tiny_train_config):
    run = train_run(tmp_path / "ignorant", "ignorant", tiny_train_config)
    result = render_run(run, "test3", 1, 0, tmp_path / "ignorant.gif", fps=8.0)
    assert result["frames"] > 0 and result["scenario"] == "test3" and result["agent"] == "ignorant"
    assert (tmp_path / "ignorant.gif").stat().st_size > 1000


def error_line(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("av-clpf: error: ")
    return lines[0]


def test_bad_input_exits_2_with_one_line(run_dir, tmp_path, capsys):
    out = tmp_path / "x.mp4"
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a run\n")
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    av_toml = scenarios_root() / "av" / "train.toml"
    cases = [
        ([str(tmp_path / "missing"), "--out", str(out)], "no such run directory"),
        ([str(foreign), "--out", str(out)], "not a complete av-clpf run"),
        ([str(run_dir), "--scenario", str(av_toml), "--out", str(out)], "a scenario of the av domain, but"),
        ([str(run_dir), "--scenario", "nowhere", "--out", str(out)], "unknown box-pushing scenario"),
        ([str(run_dir), "--out", str(not_a_dir / "x.mp4")], "is not a directory"),
        ([str(run_dir), "--out", str(tmp_path / "x.avi")], "must end in .mp4 or .gif"),
        ([str(run_dir), "--episodes", "0", "--out", str(out)], "--episodes must be a positive"),
        ([str(tmp_path / "missing"), "--out", str(tmp_path / "x.avi")], "must end in"),  # checked first
    ]
    for args, message in cases:
        assert main(["render", *args]) == 2, args
        assert message in error_line(capsys), args
    assert not out.exists() and list(tmp_path.glob(".x.*")) == []
