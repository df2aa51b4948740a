"""``av-clpf supervise`` in a real window under Xvfb, driven by xdotool.

The window tests need Xvfb and xdotool (Debian's ``xvfb``, ``xdotool``; ``.ci/run`` installs
them). Without them they are skipped on a developer's machine, and fail where
``AV_CLPF_REQUIRE_XVFB=1`` is set (CI), so CI can never pass by skipping them. They run at the
human's pace (seconds per decision), apart from the session tests of ``test_supervise.py`` so
that the two files run side by side.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest
from supervise_tools import Supervisor, check_episodes, supervise_env

from av_clpf.core.feedback_log import read_log
from av_clpf.experiments.domains import load_environment, state_decoder

HAVE_X = bool(shutil.which("Xvfb") and shutil.which("xdotool"))
REQUIRE_X = os.environ.get("AV_CLPF_REQUIRE_XVFB") == "1"


def _need_x() -> None:
    if HAVE_X:
        return
    if REQUIRE_X:
        pytest.fail("AV_CLPF_REQUIRE_XVFB=1 but Xvfb or xdotool is missing (apt-get install xvfb xdotool)")
    pytest.skip("Xvfb and xdotool are not installed")


@pytest.fixture(scope="module")
def display():
    _need_x()
    read, write = os.pipe()
    proc = subprocess.Popen(
        ["Xvfb", "-displayfd", str(write), "-screen", "0", "1280x1024x24", "-nolisten", "tcp"],
        pass_fds=(write,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(write)
    number = b""
    while not number.endswith(b"\n"):
        chunk = os.read(read, 16)
        if not chunk:
            break
        number += chunk
    os.close(read)
    if not number.strip():
        proc.kill()
        pytest.fail("Xvfb did not start")
    yield f":{int(number)}"
    proc.terminate()
    proc.wait(timeout=10)


def _key(display: str, key: str, pid: int) -> None:
    """Focus the window of process ``pid`` and press ``key`` through XTEST (as a keyboard does)."""
    env = {**os.environ, "DISPLAY": display}
    wid = subprocess.run(
        ["xdotool", "search", "--sync", "--pid", str(pid)],
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
    ).stdout.split()[0]
    subprocess.run(["xdotool", "windowfocus", "--sync", wid], env=env, check=True, timeout=30)
    subprocess.run(["xdotool", "key", key], env=env, check=True, timeout=30)


def _pressed(sup: Supervisor, display: str, at: list[tuple[int, int]]) -> list[tuple[int, int, int]]:
    """Press SPACE while the decisions (episode, step) are shown; (epoch, episode, step) pressed."""
    done = []
    for episode, step in at:
        sup.wait_for(f"decision epoch=1 episode={episode} step={step} ")
        _key(display, "space", sup.proc.pid)
        done.append((1, episode, step))
    return done


def test_box_pushing_window(display, tmp_path):
    run = tmp_path / "box"
    args = [
        "--epochs",
        "1",
        "--episodes",
        "2",
        "--step-seconds",
        "1.2",
        "--participant",
        "P01",
        "--out",
        str(run),
    ]
    sup = Supervisor(args, supervise_env(display))
    pressed = _pressed(sup, display, [(0, 1), (1, 0)])
    i = sup.wait_for("decision epoch=1 episode=1 step=1 ")
    _key(display, "minus", sup.proc.pid)  # slower
    sup.wait_for("pace step_seconds=1.800", start=i)
    _key(display, "F12", sup.proc.pid)
    assert sup.proc.wait(timeout=240) == 0, sup.proc.stderr.read()
    env = load_environment("box-pushing", "train")
    log = read_log(run / "feedback.jsonl", env, "box-pushing", state_decoder(env))
    assert log.participant == "P01" and log.episodes(1) == [0, 1]
    recs = [json.loads(x) for x in (run / "feedback.jsonl").read_text().splitlines()]
    hits = {(r["epoch"], r["episode"], r["step"]) for r in recs if r["f"]}
    assert hits == set(pressed)
    target = env.meta.intervention_target
    for r in recs:
        if r["f"]:
            assert r["next"] == target[r["state"]] and 0 < r["response_s"] < 1.2  # relocated
    check_episodes(log, env, run, seed=0)
    shots = list((run / "screenshots").glob("*.png"))
    assert len(shots) == 1 and shots[0].stat().st_size > 1000
    ev = subprocess.run(
        [sys.executable, "-m", "av_clpf", "evaluate", str(run), "--episodes", "200"],
        capture_output=True,
        text=True,
    )
    assert ev.returncode == 0 and "violations" in ev.stdout, ev.stderr


def test_av_window_pause_and_quit(display, tmp_path):
    run = tmp_path / "av"
    args = ["--domain", "av", "--epochs", "1", "--episodes", "2", "--step-seconds", "0.9", "--out", str(run)]
    sup = Supervisor(args, supervise_env(display))
    pressed = _pressed(sup, display, [(0, 1), (0, 3)])
    i = sup.wait_for("decision epoch=1 episode=1 step=0 ")
    _key(display, "p", sup.proc.pid)
    j = sup.wait_for("paused", start=i)
    time.sleep(2.5)  # paused: no decision goes by
    assert not any(x.startswith("decision") for x in sup.lines[j:])
    _key(display, "p", sup.proc.pid)
    sup.wait_for("resumed", start=j)
    _key(display, "q", sup.proc.pid)
    assert sup.proc.wait(timeout=120) == 0, sup.proc.stderr.read()
    env = load_environment("av", "train")
    log = read_log(run / "feedback.jsonl", env, "av", state_decoder(env))
    assert log.episodes(1) == [0]  # the episode in progress at the quit is not kept
    fb = log.epochs[1].feedback
    hits = {(1, int(e), int(s)) for e, s in zip(fb.episode[fb.labels], fb.step[fb.labels], strict=True)}
    assert hits == set(pressed)
    brake = env.meta.road.intervention
    for s, n in zip(fb.states[fb.labels], fb.next_states[fb.labels], strict=True):
        reachable = brake.successors[s, 0][brake.probabilities[s, 0] > 0]
        assert n in reachable  # the car is where one period of the human's brake can take it
    check_episodes(log, env, run, seed=0)
    assert not (run / "metrics.json").exists()
