"""The supervision window: pygame, at a pace a person can follow.

Each decision shows the state and the action the agent is about to take for
``step_seconds``; a key press in that time is an intervention (f = 1) in that state, otherwise
the agent acts (f = 0). Then the step is animated. Keys:

| key | what it does |
|---|---|
| SPACE | intervene in the state shown (the domain's intervention happens) |
| P | pause / resume (you may still intervene while paused) |
| - or DOWN | slower (each decision shown longer) |
| + or UP | faster |
| F12 | save a screenshot into the run directory |
| Q or ESC, or closing the window | quit; the episode in progress is not kept, the log is |

Between epochs the window shows the training progress while the models are fitted.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402

from av_clpf.supervise.config import WindowConfig  # noqa: E402

T = TypeVar("T")
TITLE = "av-clpf supervise"
"""Window title prefix."""
MIN_WIDTH = 640
"""The window is at least this wide, so the status bar fits; narrower views are centred [px]."""


class Quit(Exception):
    """The person quit (Q, ESC or the window's close button)."""


@dataclass(frozen=True)
class Decision:
    """What the person did in one state."""

    intervened: bool
    shown: float
    """Wall-clock time the state was shown [s since the epoch]."""
    response: float | None
    """Seconds from showing the state to the intervention key (None without one)."""


_BG = (24, 26, 30)
_FG = (235, 235, 235)
_DIM = (160, 164, 170)
_ALERT = (230, 60, 40)


class SupervisionWindow:
    """One pygame window; views hand it H x W x 3 frames, it adds the status bar and the keys.

    Args:
        title: Window title (after :data:`TITLE`).
        size: (width, height) of the views' frames [px].
        config: Pace and look.
        screenshots: Folder for F12 screenshots.
        echo: Print one line per decision on stdout as it is shown (for logging and tests).
    """

    def __init__(
        self,
        title: str,
        size: tuple[int, int],
        config: WindowConfig | None = None,
        screenshots: Path | None = None,
        echo: bool = False,
    ) -> None:
        self.config = config or WindowConfig()
        self.step_seconds = self.config.step_seconds
        self.echo = echo
        self.screenshots = screenshots
        self.paused = False
        self.width, self.view_height = max(int(size[0]), MIN_WIDTH), int(size[1])
        self.height = self.view_height + self.config.status_px
        try:
            pygame.display.init()
            self.screen = pygame.display.set_mode((self.width, self.height))
        except pygame.error as err:
            from av_clpf.errors import InputError

            raise InputError(
                f"no display for the supervision window ({err}): set DISPLAY, or run under Xvfb"
            ) from None
        pygame.font.init()
        pygame.display.set_caption(f"{TITLE} - {title}")
        self.font = pygame.font.Font(None, self.config.font_size)
        self.big = pygame.font.Font(None, int(self.config.font_size * 1.6))
        self.clock = pygame.time.Clock()
        self.status = ""
        self._frame: np.ndarray | None = None
        self._alert = False
        self._shots = 0

    def close(self) -> None:
        pygame.display.quit()

    # -- drawing ---------------------------------------------------------------------------------
    def _keys_line(self) -> str:
        pace = f"{self.step_seconds:.2g} s/decision"
        return f"SPACE intervene   P pause   -/+ slower/faster ({pace})   Q quit"

    def _draw(self) -> None:
        scr = self.screen
        scr.fill(_BG)
        if self._frame is not None:
            h, w = self._frame.shape[:2]
            surf = pygame.image.frombuffer(np.ascontiguousarray(self._frame).tobytes(), (w, h), "RGB")
            left = (self.width - w) // 2
            scr.blit(surf, (left, 0))
            if self._alert:
                pygame.draw.rect(scr, _ALERT, pygame.Rect(left, 0, w, h), 6)
        y = self.view_height + 4
        status = self.status + ("   [PAUSED]" if self.paused else "")
        scr.blit(self.font.render(status, True, _ALERT if self.paused else _FG), (8, y))
        scr.blit(self.font.render(self._keys_line(), True, _DIM), (8, y + self.config.font_size - 2))
        pygame.display.flip()

    def show(self, frame: np.ndarray, alert: bool = False) -> None:
        self._frame = frame
        self._alert = alert
        self._draw()

    def screen_text(self, lines: list[str]) -> None:
        """A full-window text screen (training progress, summaries)."""
        scr = self.screen
        scr.fill(_BG)
        y = 40
        for i, text in enumerate(lines):
            font = self.big if i == 0 else self.font
            colour = _FG if i == 0 else _DIM
            scr.blit(font.render(text, True, colour), (30, y))
            y += font.get_linesize() + (10 if i == 0 else 4)
        scr.blit(self.font.render(self._keys_line(), True, _DIM), (8, self.height - self.config.font_size))
        pygame.display.flip()

    def screenshot(self) -> Path | None:
        """Save the window as a PNG into ``screenshots`` (F12); None without a folder."""
        if self.screenshots is None:
            return None
        self.screenshots.mkdir(parents=True, exist_ok=True)
        self._shots += 1
        path = self.screenshots / f"screenshot-{time.strftime('%Y%m%d-%H%M%S')}-{self._shots}.png"
        pygame.image.save(self.screen, str(path))
        print(f"av-clpf supervise: screenshot {path}", file=sys.stderr)
        return path

    # -- keys ------------------------------------------------------------------------------------
    def _events(self) -> list[str]:
        """Pending commands: 'intervene', 'pause', 'slower', 'faster'; raises Quit."""
        out = []
        for ev in pygame.event.get():
            if ev.type == pygame.QUIT:
                raise Quit
            if ev.type != pygame.KEYDOWN:
                continue
            k = ev.key
            if k in (pygame.K_q, pygame.K_ESCAPE):
                raise Quit
            if k == pygame.K_SPACE:
                out.append("intervene")
            elif k == pygame.K_p:
                out.append("pause")
            elif k in (pygame.K_MINUS, pygame.K_KP_MINUS, pygame.K_DOWN):
                out.append("slower")
            elif k in (pygame.K_PLUS, pygame.K_EQUALS, pygame.K_KP_PLUS, pygame.K_UP):
                out.append("faster")
            elif k == pygame.K_F12:
                self.screenshot()
        return out

    def _pace(self, command: str) -> float:
        """Apply a pace or pause command; returns the factor the step time changed by."""
        c = self.config
        if command == "pause":
            self.paused = not self.paused
            self.say("paused" if self.paused else "resumed")
            return 1.0
        old = self.step_seconds
        scale = c.pace_factor if command == "slower" else 1 / c.pace_factor
        self.step_seconds = float(min(max(old * scale, c.min_step_seconds), c.max_step_seconds))
        self.say(f"pace step_seconds={self.step_seconds:.3f}")
        return self.step_seconds / old

    def say(self, line: str) -> None:
        """Print a line on stdout with ``echo`` (decisions, pace, pause, epochs)."""
        if self.echo:
            print(line, flush=True)

    def decide(self, frame: np.ndarray, echo: str = "") -> Decision:
        """Show a decision for ``step_seconds`` (paused: until resumed) and return what the person did."""
        self.show(frame)
        shown = time.time()
        if echo:
            self.say(f"decision {echo}")
        remaining = self.step_seconds
        last = time.perf_counter()
        while True:
            for cmd in self._events():
                if cmd == "intervene":
                    return Decision(True, shown, time.time() - shown)
                remaining *= self._pace(cmd)
                self._draw()
            now = time.perf_counter()
            if not self.paused:
                remaining -= now - last
            last = now
            if remaining <= 0:
                return Decision(False, shown, None)
            self.clock.tick(self.config.fps)

    def play(self, frames: list[np.ndarray], alert: bool = False) -> None:
        """Animate a step's frames over ``transition_share`` of the step time; keys other than
        SPACE act (an intervention is only taken while a decision is shown)."""
        if not frames:
            return
        total = self.config.transition_share * self.step_seconds
        per = total / len(frames)
        for i, frame in enumerate(frames):
            self.show(frame, alert=alert and i < len(frames) - 1)
            self.wait(per)

    def wait(self, seconds: float) -> None:
        """Keep the window alive for ``seconds`` (longer while paused)."""
        end = time.perf_counter() + seconds
        while True:
            for cmd in self._events():
                if cmd != "intervene":
                    self._pace(cmd)
                    self._draw()
            now = time.perf_counter()
            if self.paused:
                end = max(end, now + 1 / self.config.fps)
            if now >= end:
                return
            self.clock.tick(self.config.fps)

    def run(self, task: Callable[[], T], lines: Callable[[float], list[str]]) -> T:
        """Run ``task`` in a worker thread while drawing ``lines(elapsed seconds)``; its result.

        Quitting during the task waits for it to finish (a thread inside torch cannot be
        abandoned at exit), then raises :class:`Quit`.
        """
        result: dict[str, object] = {}

        def work() -> None:
            try:
                result["value"] = task()
            except BaseException as err:  # handed to the main thread
                result["error"] = err

        worker = threading.Thread(target=work, daemon=True, name="av-clpf-learning")
        start = time.perf_counter()
        worker.start()
        quitting: BaseException | None = None
        while worker.is_alive():
            try:
                if quitting is None:
                    for cmd in self._events():
                        if cmd != "intervene":
                            self._pace(cmd)
                text = lines(time.perf_counter() - start)
                if quitting is not None:
                    text = [*text, "quitting once this training step is done ..."]
                self.screen_text(text)
                worker.join(1 / self.config.fps)
            except (Quit, KeyboardInterrupt) as err:
                quitting = err
        if quitting is not None:
            raise quitting
        if "error" in result:
            raise result["error"]  # type: ignore[misc]
        return result["value"]  # type: ignore[return-value]


__all__ = ["TITLE", "Decision", "Quit", "SupervisionWindow", "WindowConfig"]
