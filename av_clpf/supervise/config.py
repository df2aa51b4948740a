"""The settings of a supervision session: its budget and the window's pace and look.

Kept apart from :mod:`~av_clpf.supervise.window` (pygame) so that the CLI reads its defaults for
``--help`` without loading pygame.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SessionConfig:
    """The training budget of one session with a person."""

    epochs: int = 5
    """Epochs of a session (a person's budget, not the paper's 10-20) [epochs]."""
    episodes: int = 10
    """Supervised episodes per epoch (the paper's simulated human: 100) [episodes]."""


@dataclass(frozen=True)
class WindowConfig:
    """Pace and look of the supervision window."""

    step_seconds: float = 1.5
    """How long each decision is shown before the agent acts [s]. A person's choice reaction
    time is about 0.4-0.6 s; reading the state and the action takes longer, so 1.5 s leaves
    time to judge. The - and + keys scale it."""
    pace_factor: float = 1.5
    """The slow-down key multiplies the step time by this, the speed-up key divides by it."""
    min_step_seconds: float = 0.1
    """Fastest pace [s per decision]."""
    max_step_seconds: float = 20.0
    """Slowest pace [s per decision]."""
    transition_share: float = 0.3
    """The animation of a step lasts this share of the step time [fraction]."""
    episode_seconds: float = 1.0
    """The summary between episodes stays this long [s]."""
    epoch_seconds: float = 2.5
    """The summary after training stays this long before the next epoch [s]."""
    fps: float = 30.0
    """Redraw and key-polling rate [Hz]."""
    status_px: int = 46
    """Height of the status bar under the view [px]."""
    font_size: int = 22
    """Status and screen text size [pt]."""

    def __post_init__(self) -> None:
        if not 0 < self.min_step_seconds <= self.step_seconds <= self.max_step_seconds:
            raise ValueError("need 0 < min_step_seconds <= step_seconds <= max_step_seconds")
        if self.pace_factor <= 1 or self.fps <= 0 or not 0 <= self.transition_share <= 1:
            raise ValueError("pace_factor > 1, fps > 0 and transition_share in [0, 1]")


__all__ = ["SessionConfig", "WindowConfig"]
