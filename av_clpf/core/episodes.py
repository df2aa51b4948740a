"""The one vectorised episode loop: many episodes of a deterministic policy at once.

Feedback collection (Algorithm 1, line 6: :func:`~av_clpf.core.feedback.collect_feedback`) and
deployment evaluation (Table II: :func:`~av_clpf.core.evaluation.rollout`) both run it; they
differ only in how one step moves the live episodes on (:data:`StepFn`): with a human who may
intervene, or by T(s, a, .) alone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from av_clpf.core.domain import Environment

StepFn = Callable[[np.ndarray, np.ndarray, np.random.Generator], tuple[np.ndarray, np.ndarray | None]]
"""(states [n], the policy's actions [n], rng) -> (next states [n], a per-visit mark [n] or None)."""


@dataclass(frozen=True)
class Visits:
    """Every visit (s_t, a_t) of a batch of episodes, step-major (step, then episode)."""

    episode: np.ndarray
    """Episode of each visit, int64 [n]."""
    step: np.ndarray
    """Step t of each visit within its episode, int64 [n]."""
    states: np.ndarray
    """s_t, int64 [n]."""
    actions: np.ndarray
    """a_t = pi(s_t), int64 [n]."""
    next_states: np.ndarray
    """Where the visit led, int64 [n]."""
    marks: np.ndarray | None
    """The step function's per-visit mark (e.g. an intervention), or None."""
    starts: np.ndarray
    """s_0 of each episode, int64 [episodes]."""
    final: np.ndarray
    """The state each episode ended in (terminal, or at the step cap), int64 [episodes]."""

    @property
    def episodes(self) -> int:
        return len(self.starts)

    def per_episode(self, values: np.ndarray) -> np.ndarray:
        """Sum of per-visit ``values`` [n] over each episode [episodes], added in step order."""
        return np.bincount(self.episode, weights=values, minlength=self.episodes)

    def episode_major(self) -> np.ndarray:
        """The permutation of visits into episode-major order (episode, then step)."""
        return np.lexsort((self.step, self.episode))


def run_episodes(
    env: Environment,
    policy: np.ndarray,
    episodes: int,
    rng: np.random.Generator,
    step: StepFn | None = None,
) -> Visits:
    """Run ``episodes`` episodes at once from ``env.sample_starts`` for at most ``env.max_steps``
    steps each; an episode ends in a terminal state. ``step`` moves the live episodes on (default:
    a draw from T(s, pi(s), .)). The random draws are the starts, then each step's draws in step order.
    """
    mdp = env.mdp
    cur = env.sample_starts(rng, episodes).astype(np.int64)
    starts = cur.copy()
    alive = ~mdp.terminal[cur]
    parts: list[tuple[np.ndarray, ...]] = []
    marks: list[np.ndarray] = []
    for t in range(env.max_steps):
        idx = np.nonzero(alive)[0]
        if len(idx) == 0:
            break
        s = cur[idx]
        a = policy[s]
        if step is None:
            nxt, mark = mdp.transitions.sample(s, a, rng), None
        else:
            nxt, mark = step(s, a, rng)
        parts.append((idx, np.full(len(s), t), s, a, nxt))
        if mark is not None:
            marks.append(mark)
        cur[idx] = nxt
        alive[idx] = ~mdp.terminal[nxt]
    empty = np.zeros(0, np.int64)
    cols = [np.concatenate(c).astype(np.int64) for c in zip(*parts, strict=True)] if parts else [empty] * 5
    return Visits(
        *cols,
        marks=np.concatenate(marks) if marks else (None if step is None else np.zeros(0, bool)),
        starts=starts,
        final=cur,
    )
