"""``av-clpf supervise`` without a window: crash safety, resumption, refusals, and the window's
key handling and drawing under SDL's dummy driver (the real window: ``test_supervise_window.py``).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from supervise_tools import Supervisor, supervise_env

from av_clpf.core.feedback_log import read_log
from av_clpf.experiments.domains import load_environment, state_decoder


def test_killed_session_resumes_with_every_episode_kept(tmp_path):
    """SIGKILL mid-episode: the log keeps every finished episode; a rerun resumes and ends with
    the same models as a session that was never interrupted (no keys: the agent is never stopped)."""
    run = tmp_path / "killed"
    args = ["--epochs", "2", "--episodes", "2", "--step-seconds", "0.1", "--out", str(run)]
    sup = Supervisor(args, supervise_env(None))
    sup.wait_for("decision epoch=1 episode=1 step=2 ")
    sup.proc.send_signal(signal.SIGKILL)
    sup.proc.wait(timeout=30)
    env = load_environment("box-pushing", "train")
    before = (run / "feedback.jsonl").read_bytes()
    log = read_log(run / "feedback.jsonl", env, "box-pushing", state_decoder(env))
    assert log.episodes(1) == [0]
    with open(run / "feedback.jsonl", "ab") as fh:  # and a write the kill cut short
        fh.write(b'{"schema": 1, "participant": "anonym')
    again = Supervisor(args, supervise_env(None))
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
    ref = Supervisor([*args[:-1], str(clean)], supervise_env(None))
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


def test_rerun_with_other_settings_is_refused(tmp_path, cli_inline):
    run = tmp_path / "s"
    base = ["supervise", "--epochs", "1", "--episodes", "1"]
    args = [*base, "--step-seconds", "0.1", "--participant", "P01", "--out", str(run)]
    r = subprocess.run(
        [sys.executable, "-m", "av_clpf", *args],
        env=supervise_env(None),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stderr
    # The refusals and the finished session's rerun in this process (no window opens).
    r = cli_inline(*args[:-4], "--participant", "P02", "--out", str(run))
    assert r.returncode == 2 and "participant = 'P01', not 'P02'" in r.stderr
    r = cli_inline(*args)
    assert r.returncode == 0 and "the session is complete" in r.stdout
    r = cli_inline(*base, "--agent", "ignorant", "--out", str(tmp_path / "x"))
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
