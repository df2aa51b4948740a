"""CLI smoke runs with tiny budgets, in a subprocess (as a user runs them)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


def av_clpf(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "av_clpf", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


def test_train_then_evaluate(tmp_path):
    run = tmp_path / "run"
    p = av_clpf(
        "train",
        "--domain",
        "box-pushing",
        "--scenario",
        "train",
        "--agent",
        "U(1,4)",
        "--epochs",
        "1",
        "--seed",
        "1",
        "--human-beta",
        "0.5",
        "--out",
        str(run),
    )
    assert p.returncode == 0, p.stderr
    metrics = json.loads((run / "metrics.json").read_text())
    assert len(metrics["epochs"]) == 1 and 0 <= metrics["epochs"][0]["c_acc"] <= 1
    assert (run / "models.pt").is_file()
    out = tmp_path / "eval.json"
    # From another working directory, on a test map: nothing depends on the cwd.
    p = av_clpf(
        "evaluate", str(run), "--scenario", "test2", "--episodes", "300", "--json", str(out), cwd=tmp_path
    )
    assert p.returncode == 0, p.stderr
    result = json.loads(out.read_text())
    assert result["env"] == "test2" and result["episodes"] == 300
    assert {
        "violations",
        "violations_ci95",
        "reward",
        "reward_ci95",
        "c_acc",
        "c_precision",
        "c_recall",
        "success",
        "steps",
        "min_violations",
    } <= set(result)
    assert "reached the goal" in p.stdout and "steps" in p.stdout


def test_reproduce_tiny(tmp_path):
    out = tmp_path / "rep"
    p = av_clpf(
        "reproduce",
        "box-pushing",
        "--out",
        str(out),
        "--epochs",
        "1",
        "--episodes",
        "200",
        "--workers",
        "1",
        "--agent",
        "ignorant",
        "--agent",
        "reactive",
        "--agent",
        "tN(3,0.25)",
        "--agent",
        "oracle",
    )
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["domain"] == "box-pushing" and s["train_env"] == "train"
    assert s["test_envs"] == ["test1", "test2", "test3", "unavoidable"]
    for agent in ("ignorant", "reactive", "tN(3,0.25)", "oracle"):
        for env in ("train", "test1", "test2", "test3", "unavoidable"):
            e = s["agents"][agent]["envs"][env]
            assert e["episodes"] == 200
            assert {"c_acc", "violations", "reward_ci95", "success", "steps", "min_violations"} <= set(e)
    assert s["agents"]["oracle"]["envs"]["unavoidable"]["min_violations"] > 0
    assert len(s["agents"]["reactive"]["epochs"]) == 1
    for f in ("table1.md", "table2.md", "table1.csv", "table2.csv", "heatmaps.png", "findings.md"):
        assert (out / f).stat().st_size > 0
    assert not (out / ".av-clpf.lock").exists()  # removed on a normal exit
    table2 = (out / "table2.md").read_text()
    assert "(0.33, -2.9)" in table2.replace("[", "(").replace("]", ")")
    assert "reach " in table2 and "(fewest violations possible)" in table2
    assert "reaches the goal" in (out / "findings.md").read_text()


@pytest.mark.parametrize(
    "args, message",
    [
        (["train", "--agent", "proactive", "--out", "X"], "unknown agent"),
        (["train", "--agent", "U(1,", "--out", "X"], "unknown agent"),
        (["train", "--agent", "reactive", "--scenario", "nope.map", "--out", "X"], "nope.map"),
        (
            ["train", "--agent", "reactive", "--scenario", "no-such-map", "--out", "X"],
            "unknown box-pushing scenario",
        ),
        (["train", "--agent", "reactive", "--human-eps", "0", "--out", "X"], "eps"),
        (["train", "--agent", "reactive", "--human-eps", "1.5", "--out", "X"], "eps"),
        (["train", "--agent", "reactive", "--epochs", "-1", "--out", "X"], "epochs"),
        (["evaluate", "no-such-run"], "no such run directory"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, args, message, cli_inline):
    # In this process (main(), as `python -m av_clpf` calls it): a subprocess per refusal was
    # seconds of torch import each. The subprocess's own wiring: test_malformed_map_names_file_line_column.
    args = [str(tmp_path / "new" / a) if a == "X" else a for a in args]
    p = cli_inline(*args, cwd=tmp_path)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in p.stderr
    assert not (tmp_path / "new").exists()  # a refused command leaves no folder it created


def test_malformed_map_names_file_line_column(tmp_path):
    bad = tmp_path / "bad.map"
    bad.write_text("3\n3\nxxx\nx?x\nxxx\n")
    p = av_clpf("train", "--agent", "reactive", "--scenario", str(bad), "--out", str(tmp_path / "r"))
    assert p.returncode == 2
    assert f"{bad}:4:2" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert "Traceback" not in p.stderr and not (tmp_path / "r").exists()


def run_ignorant_and_tn(out: Path, *networks: str, episodes: int) -> dict:
    """``av-clpf run`` of ignorant and tN(4,0.5) for one epoch; the summary."""
    tests = [arg for n in networks[1:] for arg in ("--test", n)]
    agents = ["--agent", "ignorant", "--agent", "tN(4,0.5)"]
    budget = ["--epochs", "1", "--episodes", str(episodes), "--workers", "1"]
    p = av_clpf("run", networks[0], *tests, *agents, *budget, "--out", str(out))
    assert p.returncode == 0, p.stderr
    return json.loads((out / "summary.json").read_text())


def test_run_on_sumo_networks(tmp_path):
    s = run_ignorant_and_tn(tmp_path / "run", "train", "test3", episodes=100)
    assert s["domain"] == "av" and s["train_env"] == "train" and s["test_envs"] == ["test3"]
    assert set(s["agents"]) == {"ignorant", "tN(4,0.5)"}
    assert s["agents"]["tN(4,0.5)"]["envs"]["test3"]["episodes"] == 100
    assert s["paper"] is False  # not the paper's test networks: its numbers are not shown
    assert "([1.04, -14.07])" not in (tmp_path / "run" / "table2.md").read_text()
    assert not (tmp_path / "run" / ".av-clpf.lock").exists()


@pytest.mark.parametrize(
    "content, suffix, message",
    [
        (b"this is not xml", ".net.xml", "not XML"),
        (b"some notes, not a network\n", ".txt", "not XML"),
        (b"<routes><vehicle id='a'/></routes>", ".net.xml", "expected <net>"),
        (b"\x1f\x8b\x08\x00garbage", ".net.xml.gz", ""),
        (b"", ".net.xml", "no element found"),
    ],
)
def test_bad_networks_exit_2(tmp_path, content, suffix, message, cli_inline):
    bad = tmp_path / f"bad{suffix}"
    bad.write_bytes(content)
    p = cli_inline("run", str(bad), "--epochs", "1", "--episodes", "10", "--out", str(tmp_path / "o"))
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and message in lines[0] and "Traceback" not in p.stderr
    assert "SUMO network" in lines[0]  # says what was expected
    assert not (tmp_path / "o").exists()  # refused: the output folder it created is gone


def test_an_error_in_an_existing_directory_leaves_it_without_a_lock(tmp_path, cli_inline):
    out = tmp_path / "existing"
    out.mkdir()
    bad = tmp_path / "notes.txt"
    bad.write_text("not a network\n")
    p = cli_inline("run", "train", "--test", str(bad), "--epochs", "1", "--out", str(out))
    assert p.returncode == 2 and "SUMO network" in p.stderr, p.stderr
    assert out.is_dir() and list(out.iterdir()) == []  # the folder was the user's: kept, and no lock


def test_help_has_a_line_per_option_defaults_from_the_configs_and_no_markup(monkeypatch):
    import argparse
    import dataclasses

    from av_clpf import cli
    from av_clpf.experiments import bench
    from av_clpf.supervise import config

    monkeypatch.setattr(
        config, "SessionConfig", dataclasses.make_dataclass("S", [("epochs", int, 7), ("episodes", int, 11)])
    )
    monkeypatch.setattr(bench, "E2E_EPOCHS", 9)
    parser = cli.build_parser()
    assert "``" not in parser.format_help()
    commands = parser._subparsers._group_actions[0].choices
    assert set(commands) == set(cli.COMMANDS)
    for name, sub in commands.items():
        text = sub.format_help()
        assert "``" not in text and ":class:" not in text and ":func:" not in text, name
        for action in sub._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help, f"{name} {action.option_strings or action.dest}: no help line"
    supervise = " ".join(commands["supervise"].format_help().split())
    assert "training epochs (default 7)" in supervise and "per epoch (default 11)" in supervise
    step = config.WindowConfig()
    assert (
        f"{step.min_step_seconds:g} to {step.max_step_seconds:g} (default {step.step_seconds:g})" in supervise
    )
    assert "per domain (default 9)" in " ".join(commands["bench"].format_help().split())


def test_env_keys_disambiguate_equal_stems(tmp_path):
    import shutil

    from av_clpf.experiments.study import env_keys
    from av_clpf.scenarios import resolve

    src = resolve("av", "test3")
    net = src.parent / "test3.net.xml.gz"
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        shutil.copy(net, tmp_path / d / "osm.net.xml.gz")
    keys = env_keys(
        "av", ["train", str(tmp_path / "a" / "osm.net.xml.gz"), str(tmp_path / "b" / "osm.net.xml.gz")]
    )
    assert keys == ("train", "a-osm", "b-osm")


def test_dead_end_crossing_loads_trains_and_renders(tmp_path):
    """The bundled single crossing (one junction, four dead-end arms) runs end to end."""
    out = tmp_path / "run"
    s = run_ignorant_and_tn(out, "crossing", episodes=200)
    learner = s["agents"]["tN(4,0.5)"]
    assert s["train_env"] == "crossing" and learner["epochs"][0]["interventions"] > 0
    assert learner["envs"]["crossing"]["success"] == 1.0
    video = tmp_path / "crossing.mp4"
    run_dir = out / "runs" / "tN_4_0.5"
    p = av_clpf("render", str(run_dir), "--episodes", "1", "--supervised", "--out", str(video))
    assert p.returncode == 0, p.stderr
    assert video.stat().st_size > 10_000 and "frames" in p.stdout
