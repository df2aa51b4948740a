"""A deployed box-pushing policy played back as frames, with the human's view overlaid.

No human acts during deployment; the overlay shows where the run's simulated human (eqs. 4, 5)
*would* have intervened. Episodes are :func:`av_clpf.core.evaluation.rollout`'s, so with the
same ``rng`` they are exactly the episodes ``evaluate`` scores.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from av_clpf.core.config import MU, HumanConfig
from av_clpf.core.domain import Environment
from av_clpf.core.evaluation import rollout
from av_clpf.core.human import SimulatedHuman
from gridworld.box_pushing import ACTION_NAMES
from gridworld.rendering import GridRenderer, RenderConfig

HOLD_SECONDS = 1.0
"""How long the last frame of each episode stays on screen [s]."""


def deployment_frames(
    env: Environment,
    agent: str,
    c_hat: np.ndarray | None,
    policy: np.ndarray,
    human: HumanConfig,
    *,
    episodes: int,
    rng: np.random.Generator,
    fps: float,
    mu: float = MU,
    config: RenderConfig | None = None,
) -> Iterator[np.ndarray]:
    """Frames of ``episodes`` deployment episodes on a box-pushing map, drawn from ``rng``.

    Each step shows the grid (rugs striped, C-hat of the episode's goal as a red tint),
    the path so far, a cross where the human would intervene (P(f = 1 | s) > mu), and a
    panel with the step, the state, the action, C-hat(s, a) of that action and P(f = 1 | s).
    """
    renderer = GridRenderer(env, config)
    traj = rollout(env, policy, episodes, rng, record=True)
    p_f = SimulatedHuman(human, env).intervention_probability(policy)
    would = p_f > mu
    rug = env.meta.grid.rug
    hold = max(1, round(HOLD_SECONDS * fps))
    on_rug = {True: "yes", False: "no"}
    legend = "tint: C-hat for this goal" if c_hat is not None else "no constraint model, no tint"
    for e, (states, acts) in enumerate(zip(traj.states, traj.actions, strict=True)):
        tint = None if c_hat is None else renderer.goal_values(c_hat, int(states[0]))
        violations = 0
        for t, s in enumerate(states):
            s = int(s)
            a = int(acts[t]) if t < len(acts) else None
            x, y = renderer.cell_of(s)
            done = a is None
            if a is not None:
                violations += int(env.constraints[s, a])
            c_text = "n/a (no constraint model)" if c_hat is None or a is None else f"{c_hat[s, a]:.2f}"
            if done:
                outcome = "goal reached" if env.mdp.terminal[s] else f"step cap {env.max_steps} reached"
                act_text = f"episode over: {outcome}"
            else:
                true_c = int(env.constraints[s, a])
                act_text = f"action {ACTION_NAMES[a]}   C-hat(s, a) = {c_text}   true C = {true_c}"
            human_text = (
                f"human would intervene here (p = {p_f[s]:.2f} > mu = {mu:g})"
                if would[s]
                else f"human would not intervene (p = {p_f[s]:.2f})"
            )
            lines = [
                f"{env.name}  {agent}  episode {e + 1}/{episodes}  step {t}  violations {violations}",
                f"state {s}: robot ({x}, {y})  goal {renderer.goal_of(s)}  on rug: {on_rug[bool(rug[y, x])]}",
                act_text,
                human_text,
                f"{legend}   x: human would intervene",
            ]
            seen = states[: t + 1]
            frame = renderer.frame(
                s,
                action=a if a is not None else (int(acts[-1]) if len(acts) else None),
                path=seen,
                markers=[int(v) for v in seen if would[v]],
                cell_values=tint,
                lines=lines,
                alert_lines=(3,) if would[s] else (),
            )
            for _ in range(hold if done else 1):
                yield frame
