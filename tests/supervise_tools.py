"""What the ``av-clpf supervise`` tests share: the command in a subprocess with its echo lines
read as they come, its environment, and the replay of a logged session."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from av_clpf.core.feedback import advance
from av_clpf.core.feedback_log import load_policy
from av_clpf.core.training import collection_rng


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


def supervise_env(display: str | None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("SDL_VIDEODRIVER", None)
    if display is None:
        env["SDL_VIDEODRIVER"] = "dummy"
    else:
        env["DISPLAY"] = display
    return env


def check_episodes(log, env, run_dir: Path, seed: int) -> None:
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
