"""``av-clpf supervise``: a real window under Xvfb driven by xdotool, and crash safety.

The window tests need Xvfb and xdotool (Debian's ``xvfb``, ``xdotool``; ``.ci/run`` installs
them). Without them they are skipped on a developer's machine, and fail where
``AV_CLPF_REQUIRE_XVFB=1`` is set (CI), so CI can never pass by skipping them.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from av_clpf.core.feedback import advance
from av_clpf.core.feedback_log import load_policy, read_log
from av_clpf.core.training import collection_rng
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


class Supervisor:
    """``av-clpf supervise`` in a subprocess, with its echo lines read as they come."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "av_clpf", "supervise", "--echo", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.lines: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.strip())
                self._cond.notify_all()
        with self._cond:
            self.lines.append("<eof>")
            self._cond.notify_all()

    def wait_for(self, prefix: str, timeout: float = 120.0, start: int = 0) -> int:
        """Index of the first line from ``start`` on that starts with ``prefix``."""
        end = time.monotonic() + timeout
        with self._cond:
            while True:
                for i in range(start, len(self.lines)):
                    if self.lines[i].startswith(prefix):
                        return i
                    if self.lines[i] == "<eof>":
                        raise AssertionError(f"supervise ended before {prefix!r}: {self.proc.stderr.read()}")
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {prefix!r} within {timeout} s; saw {self.lines[-5:]}")
                self._cond.wait(left)


def _env(display: str | None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("SDL_VIDEODRIVER", None)
    if display is None:
        env["SDL_VIDEODRIVER"] = "dummy"
    else:
        env["DISPLAY"] = display
    return env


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


def _check_episodes(log, env, run_dir: Path, seed: int) -> None:
    """Replay every logged episode on its own stream: same start, the logged policy's actions,
    and each next state from the domain's step (``Environment.intervene`` where f = 1)."""
    for epoch, ep in log.epochs.items():
        policy = load_policy(run_dir, ep.policy, env.mdp.num_states)
        fb = ep.feedback
        for k in ep.episodes:
            rows = np.nonzero(fb.episode == k)[0]
            rng = collection_rng(seed, epoch, k)
            s = int(env.sample_starts(rng, 1)[0])
            for i in rows:
                assert fb.states[i] == s and fb.actions[i] == policy[s]
                f = np.array([fb.labels[i]])
                s = int(advance(env, np.array([s]), np.array([policy[s]]), f, rng)[0])
                assert fb.next_states[i] == s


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
    sup = Supervisor(args, _env(display))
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
    _check_episodes(log, env, run, seed=0)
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
    sup = Supervisor(args, _env(display))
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
    _check_episodes(log, env, run, seed=0)
    assert not (run / "metrics.json").exists()


def test_killed_session_resumes_with_every_episode_kept(tmp_path):
    """SIGKILL mid-episode: the log keeps every finished episode; a rerun resumes and ends with
    the same models as a session that was never interrupted (no keys: the agent is never stopped)."""
    run = tmp_path / "killed"
    args = ["--epochs", "2", "--episodes", "2", "--step-seconds", "0.1", "--out", str(run)]
    sup = Supervisor(args, _env(None))
    sup.wait_for("decision epoch=1 episode=1 step=2 ")
    sup.proc.send_signal(signal.SIGKILL)
    sup.proc.wait(timeout=30)
    env = load_environment("box-pushing", "train")
    before = (run / "feedback.jsonl").read_bytes()
    log = read_log(run / "feedback.jsonl", env, "box-pushing", state_decoder(env))
    assert log.episodes(1) == [0]
    with open(run / "feedback.jsonl", "ab") as fh:  # and a write the kill cut short
        fh.write(b'{"schema": 1, "participant": "anonym')
    again = Supervisor(args, _env(None))
    first = again.wait_for("decision")
    assert again.lines[first].startswith("decision epoch=1 episode=1 step=0 ")  # episode 0 is not shown again
    assert again.proc.wait(timeout=240) == 0
    err = again.proc.stderr.read()
    assert "truncated last line skipped" in err and "dropped 36 bytes" in err, err
    after = (run / "feedback.jsonl").read_bytes()
    assert after.startswith(before[: log.valid_bytes])
    full = read_log(run / "feedback.jsonl", env, "box-pushing", state_decoder(env))
    assert full.episodes(1) == full.episodes(2) == [0, 1]
    clean = tmp_path / "clean"
    ref = Supervisor([*args[:-1], str(clean)], _env(None))
    assert ref.proc.wait(timeout=240) == 0
    a, b = (json.loads((d / "metrics.json").read_text())["epochs"] for d in (run, clean))
    strip = lambda es: [{k: v for k, v in e.items() if k != "seconds"} for e in es]  # noqa: E731
    assert strip(a) == strip(b)


def test_window_keys_without_a_display():
    """The key handling itself, with SDL's dummy driver and posted key events."""
    import pygame

    from av_clpf.supervise.window import Quit, SupervisionWindow, WindowConfig

    win = SupervisionWindow("keys", (320, 200), WindowConfig(step_seconds=1.0))
    frame = np.zeros((200, 320, 3), np.uint8)
    try:
        for key in (pygame.K_MINUS, pygame.K_SPACE):
            pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=key))
        d = win.decide(frame)
        assert d.intervened and d.response is not None and win.step_seconds == pytest.approx(1.5)
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_UP))
        t0 = time.perf_counter()
        d = win.decide(frame)  # no key: the agent acts after the (now 1.0 s) step time
        assert not d.intervened and 0.9 < time.perf_counter() - t0 < 3.0
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_q))
        with pytest.raises(Quit):
            win.decide(frame)
    finally:
        win.close()


QUIT_DURING_TRAINING = """
import os
os.environ["SDL_VIDEODRIVER"] = "dummy"
import torch
from av_clpf.supervise.window import Quit, SupervisionWindow
import pygame
w = SupervisionWindow("t", (300, 200))
pygame.event.post(pygame.event.Event(pygame.QUIT))
def task():
    x = torch.randn(600, 600)
    for _ in range(100):
        x = torch.tanh(x @ x / 600)
    return 1
try:
    w.run(task, lambda s: ["training"])
except Quit:
    print("quit")
w.close()
"""


def test_quit_during_training_exits_cleanly():
    """Quitting while the models are fitted waits for the step: no abort at exit."""
    r = subprocess.run(
        [sys.executable, "-c", QUIT_DURING_TRAINING], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and r.stdout.strip() == "quit", r.stderr


def test_rerun_with_other_settings_is_refused(tmp_path):
    run = tmp_path / "s"
    base = [sys.executable, "-m", "av_clpf", "supervise", "--epochs", "1", "--episodes", "1"]
    args = [*base, "--step-seconds", "0.1", "--participant", "P01", "--out", str(run)]
    r = subprocess.run(args, env=_env(None), capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(
        [*args[:-4], "--participant", "P02", "--out", str(run)],
        env=_env(None),
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "participant = 'P01', not 'P02'" in r.stderr
    r = subprocess.run(args, env=_env(None), capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and "the session is complete" in r.stdout
    r = subprocess.run(
        [*base, "--agent", "ignorant", "--out", str(tmp_path / "x")],
        env=_env(None),
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "needs a learning agent" in r.stderr


def _pixels(frame: np.ndarray, colour: tuple[int, int, int]) -> int:
    return int((np.abs(frame.astype(int) - np.array(colour)).sum(axis=2) < 40).sum())


def test_road_view_draws_the_ego_at_a_visible_size_and_an_obstruction_when_o_is_1(monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    from av_clpf.supervise.road_view import CAMERA, EGO_COLOUR, OBSTACLE_COLOUR, RoadView

    env = load_environment("av", "train")
    view = RoadView(env)
    layout = env.meta.layout
    goal, e, _, pr, _, _ = (int(v[0]) for v in layout.decode(env.sample_starts(np.random.default_rng(1), 1)))
    near = layout.num_positions - 2  # inside the near zone, where o can be 1
    frames = {o: view.frame(int(layout.encode(goal, e, o, pr, 1, near)), None) for o in (0, 1)}
    car = 5.0 * 2.0 * CAMERA.min_scaling**2  # a 5 m x 2 m car at the widest zoom [px]
    for frame in frames.values():
        assert _pixels(frame, EGO_COLOUR) >= 0.8 * car  # the ego: at least ~30 x 12 px
    assert _pixels(frames[1], OBSTACLE_COLOUR) >= 0.8 * car  # o = 1: a car stands in the junction
    assert _pixels(frames[0], OBSTACLE_COLOUR) == 0  # o = 0: none
