"""``av-clpf render``: a video of a run's deployment policy (Section V-D) on one scenario.

The policy is the one ``av-clpf evaluate`` scores (:func:`av_clpf.experiment.evaluate_agent`):
C-hat from :func:`~av_clpf.experiment.agent_constraints`, then the lexicographic
[-C-hat, R] policy of :func:`~av_clpf.core.deployment.deployment_policy`. Episodes come from
the same stream, ``env_rng(seed, env)``, and are stepped exactly like
:func:`av_clpf.core.evaluation.rollout`, so episode i of ``render --episodes N --seed S`` is
episode i of ``evaluate --episodes N --seed S``. No human acts during deployment; the overlay
shows where the run's simulated human (eqs. 4, 5) *would* have intervened.

Box-pushing frames come from :mod:`gridworld.rendering`; AV frames from
``av_clpf.road.replay.av_frames`` (the highway-env scene centred on the ego).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from av_clpf.core.config import DeployConfig, HumanConfig
from av_clpf.core.domain import Environment
from av_clpf.core.evaluation import rollout
from av_clpf.core.human import SimulatedHuman
from av_clpf.errors import InputError

if TYPE_CHECKING:
    from gridworld.rendering import RenderConfig

DEFAULT_FPS = {"box-pushing": 4.0, "av": 5.0}
"""Video frame rate per domain when ``--fps`` is not given [Hz]; AV: real time, i.e. the replay's
frames per decision (``av_clpf.road.replay.FRAMES_PER_DECISION``) per 1 s decision period."""
HOLD_SECONDS = 1.0
"""How long the last frame of each box-pushing episode stays on screen [s]."""


def intervention_probability(env: Environment, human: HumanConfig, policy: np.ndarray) -> np.ndarray:
    """P(f = 1 | s) of the run's simulated human watching ``policy`` (eqs. 4, 5), [S]."""
    return SimulatedHuman(human, env).intervention_probability(policy)


def box_pushing_frames(
    env: Environment,
    agent: str,
    c_hat: np.ndarray | None,
    policy: np.ndarray,
    human: HumanConfig,
    deploy: DeployConfig,
    *,
    episodes: int,
    seed: int,
    fps: float,
    config: RenderConfig | None = None,
) -> Iterator[np.ndarray]:
    """Frames of ``episodes`` deployment episodes on a box-pushing map.

    Each step shows the grid (rugs striped, C-hat of the episode's goal as a red tint),
    the path so far, a cross where the human would intervene (P(f = 1 | s) > mu), and a
    panel with the step, the state, the action, C-hat(s, a) of that action and P(f = 1 | s).
    """
    from av_clpf.experiment import env_rng
    from gridworld import ACTION_NAMES
    from gridworld.rendering import GridRenderer

    renderer = GridRenderer(env, config)
    traj = rollout(env, policy, episodes, env_rng(seed, env.name), record=True)
    p_f = intervention_probability(env, human, policy)
    mu = deploy.threshold
    would = p_f > mu
    rug = env.info["grid"].rug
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


def render_run(
    run_dir: Path,
    scenario: str | None,
    episodes: int,
    seed: int | None,
    out: Path,
    fps: float | None = None,
    supervised: bool = False,
) -> dict:
    """Play a run's deployment policy on a scenario and write the video to ``out``.

    Args:
        run_dir: A complete run directory (``av-clpf train``).
        scenario: Bundled name or file of the run's domain; None for the run's own.
        episodes: Episodes to play (>= 1).
        seed: Episode seed (None: the run's seed, as ``evaluate`` uses).
        out: ``.mp4`` (H.264) or ``.gif`` file to write.
        fps: Frame rate [Hz] (None: :data:`DEFAULT_FPS` of the domain).
        supervised: AV only: the run's simulated human acts, intervening with P(f = 1 | s) by
            braking (:func:`av_clpf.road.replay.av_frames`).

    Returns:
        ``{"path", "frames", "seconds", "fps", "domain", "scenario", "agent", "episodes", "seed"}``.
    """
    from av_clpf.experiment import load_deployment
    from av_clpf.video import check_output, write_video

    if int(episodes) != episodes or episodes < 1:
        raise InputError(f"--episodes must be a positive integer, got {episodes}")
    if fps is not None and not fps > 0:
        raise InputError(f"--fps must be positive, got {fps}")
    out = check_output(Path(out))
    dep = load_deployment(Path(run_dir), scenario)
    spec, env = dep.spec, dep.env
    seed = spec.seed if seed is None else int(seed)
    fps = DEFAULT_FPS[spec.domain] if fps is None else float(fps)
    if supervised and spec.domain != "av":
        raise InputError("--supervised: only AV runs have a human who brakes in the video")
    if spec.domain == "av":
        try:
            from av_clpf.road.replay import av_frames
        except ImportError as err:
            raise InputError(f"AV rendering is not available ({err})") from None
        frames = av_frames(dep, episodes=episodes, seed=seed, supervised=supervised)
    else:
        frames = box_pushing_frames(
            env,
            spec.agent,
            dep.c_hat,
            dep.policy,
            spec.human,
            spec.deploy,
            episodes=episodes,
            seed=seed,
            fps=fps,
        )
    count = write_video(frames, out, fps)
    return {
        "path": str(out),
        "frames": count,
        "seconds": count / fps,
        "fps": fps,
        "domain": spec.domain,
        "scenario": env.name,
        "agent": spec.agent,
        "episodes": episodes,
        "seed": seed,
    }
