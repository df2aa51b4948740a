"""``av-clpf sumo-eval``: deploy a trained AV run in SUMO closed loop (paper Section VI-A-2).

The deployment policy is exactly the one ``evaluate`` scores on the tabular MDP (the
lexicographic MDP over [-C-hat, R], or the nominal policy for ``ignorant``); here it drives an
ego car through SUMO background traffic (:mod:`av_clpf.road.sumo_loop`).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from av_clpf.errors import InputError

DEFAULT_EPISODES = 100
"""Ego trips per evaluation [episodes]."""


def _check_json(path: Path) -> None:
    """The JSON output can be written: its folder exists or can be made, and it is no folder."""
    from av_clpf.runs import check_writable

    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a JSON file path")
    check_writable(path.parent if str(path.parent) else Path("."))


def sumo_eval(
    run_dir: Path,
    *,
    scenario: str | None = None,
    episodes: int = DEFAULT_EPISODES,
    seed: int | None = None,
    json_path: Path | None = None,
    progress: bool = True,
) -> dict:
    """Load a run, deploy it as ``evaluate`` does and score it in SUMO; returns the result dict.

    Every input is checked before the simulation starts; bad input raises :class:`InputError`.
    """
    from av_clpf.experiment import load_deployment

    if json_path is not None:
        _check_json(Path(json_path))
    dep = load_deployment(Path(run_dir), scenario, domain="av")
    spec, env, policy = dep.spec, dep.env, dep.policy

    from av_clpf.road.grounding import GroundingConfig
    from av_clpf.road.sumo_loop import SumoLoopConfig, sumo_rollouts
    from av_clpf.runs import write_json

    seed = spec.seed if seed is None else seed
    loop, grounding = SumoLoopConfig(), GroundingConfig()
    m = sumo_rollouts(
        env, policy, episodes=episodes, seed=seed, config=loop, grounding=grounding, progress=progress
    )
    result = {
        "agent": spec.agent,
        "domain": spec.domain,
        "env": env.name,
        "world": "sumo",
        "seed": seed,
        **m,
        "sumo_config": asdict(loop),
        "grounding_config": asdict(grounding),
    }
    print(
        f"{spec.agent} on {env.name} (SUMO): violations {m['violations']:.3f} ± {m['violations_ci95']:.3f}"
        f" (c1 {m['c1']:.3f}, c2 {m['c2']:.3f}), collisions {m['collisions']:.3f}"
        f" (ego at fault {m['at_fault']:.3f}),"
        f" emergency brakes {m['emergency_brakes']:.3f}, success {m['success']:.3f},"
        f" travel time {m['travel_time']:.1f} s  [{m['episodes']} episodes]"
    )
    if json_path is not None:
        write_json(Path(json_path), result)
    return result
