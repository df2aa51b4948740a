"""``av-clpf render``: a video of a run's deployment policy (Section V-D) on one scenario.

The policy is the one ``av-clpf evaluate`` scores (:func:`~av_clpf.experiments.deploying.load_deployment`),
and episode i of ``render --episodes N --seed S`` is episode i of ``evaluate --episodes N --seed S``
(box-pushing). Frames come from :func:`gridworld.replay.deployment_frames` (box-pushing) and
:func:`av_clpf.worlds.replay.av_frames` (AV: the highway-env scene centred on the ego);
:mod:`av_clpf.video` writes them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args
from av_clpf.errors import InputError

HELP = "a video of a run's deployment policy, with the human's view overlaid"
DEFAULT_EPISODES = 3
"""Episodes a video plays when ``--episodes`` is not given [episodes]."""
BOX_PUSHING_FPS = 4.0
"""Box-pushing's video frame rate when ``--fps`` is not given: four grid steps a second [Hz]."""


def default_fps(domain: str) -> float:
    """The frame rate when ``--fps`` is not given [Hz]. AV: real time, the replay's
    :data:`~av_clpf.worlds.replay.FRAMES_PER_DECISION` frames per decision period."""
    if domain == "av":
        from av_clpf.road.discretize import AVConfig
        from av_clpf.worlds.replay import FRAMES_PER_DECISION

        return FRAMES_PER_DECISION / AVConfig().decision_period
    return BOX_PUSHING_FPS


def add_arguments(p: argparse.ArgumentParser) -> None:
    _args.add_run(p)
    _args.add_episodes(p, "episodes to play", default=DEFAULT_EPISODES)
    _args.add_seed(p, "episode seed", default=None)
    from av_clpf.scenarios import DOMAINS

    fps = ", ".join(f"{default_fps(d):g} {d}" for d in DOMAINS)
    p.add_argument("--fps", type=float, default=None, help=f"frame rate [Hz] (default {fps})")
    p.add_argument("--out", required=True, help="video file to write (.mp4 or .gif)")
    p.add_argument(
        "--supervised", action="store_true", help="AV: the run's simulated human acts (intervenes by braking)"
    )


def run(args: argparse.Namespace) -> int:
    r = render_run(
        Path(args.run_dir), args.scenario, args.episodes, args.seed, Path(args.out), args.fps, args.supervised
    )
    print(
        f"wrote {r['frames']} frames ({r['seconds']:.1f} s at {r['fps']:g} fps) of {r['agent']} on "
        f"{r['scenario']}, {r['episodes']} episodes, seed {r['seed']}, to {r['path']}"
    )
    return 0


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
        fps: Frame rate [Hz] (None: :func:`default_fps` of the domain).
        supervised: AV only: the run's simulated human acts, intervening with P(f = 1 | s) by
            braking (:func:`av_clpf.worlds.replay.av_frames`).

    Returns:
        ``{"path", "frames", "seconds", "fps", "domain", "scenario", "agent", "episodes", "seed"}``.
    """
    from av_clpf.experiments.deploying import load_deployment
    from av_clpf.video import check_output, write_video

    if int(episodes) != episodes or episodes < 1:
        raise InputError(f"--episodes must be a positive integer, got {episodes}")
    if fps is not None and not fps > 0:
        raise InputError(f"--fps must be positive, got {fps}")
    out = check_output(Path(out))
    dep = load_deployment(Path(run_dir), scenario)
    spec, env = dep.spec, dep.env
    seed = spec.seed if seed is None else int(seed)
    fps = default_fps(spec.domain) if fps is None else float(fps)
    if supervised and spec.domain != "av":
        raise InputError("--supervised: only AV runs have a human who brakes in the video")
    if spec.domain == "av":
        try:
            from av_clpf.worlds.replay import av_frames
        except ImportError as err:
            raise InputError(f"AV rendering is not available ({err})") from None
        frames = av_frames(dep, episodes=episodes, seed=seed, supervised=supervised)
    else:
        from av_clpf.experiments.deploying import env_rng
        from gridworld.replay import deployment_frames

        frames = deployment_frames(
            env,
            spec.agent,
            dep.c_hat,
            dep.policy,
            spec.human,
            episodes=episodes,
            rng=env_rng(seed, env.name),
            fps=fps,
            mu=spec.deploy.threshold,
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
