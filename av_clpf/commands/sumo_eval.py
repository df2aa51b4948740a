"""``av-clpf sumo-eval``: deploy a trained AV run in SUMO closed loop (paper Section VI-A-2).

The deployment policy is exactly the one ``evaluate`` scores on the tabular MDP (the
lexicographic MDP over [-C-hat, R], or the nominal policy for ``ignorant``); here it drives an
ego car through SUMO background traffic (:mod:`av_clpf.worlds.sumo_loop`).
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path

from av_clpf.commands import _args

HELP = "deploy an AV run in SUMO closed loop with background traffic"
DEFAULT_EPISODES = 100
"""Ego trips per evaluation [episodes]."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    _args.add_run(p, av_only=True)
    _args.add_episodes(p, "ego trips", default=DEFAULT_EPISODES)
    _args.add_seed(p, "seed of the trips, the traffic and SUMO", default=None)
    p.add_argument("--json", default=None, help="also write the metrics to this JSON file")


def run(args: argparse.Namespace) -> int:
    sumo_eval(
        Path(args.run_dir),
        scenario=args.scenario,
        episodes=args.episodes,
        seed=args.seed,
        json_path=args.json,
    )
    return 0


def sumo_eval(
    run_dir: Path,
    *,
    scenario: str | None = None,
    episodes: int = DEFAULT_EPISODES,
    seed: int | None = None,
    json_path: str | Path | None = None,
    progress: bool = True,
) -> dict:
    """Load a run, deploy it as ``evaluate`` does and score it in SUMO; returns the result dict.

    Every input is checked before the simulation starts; bad input raises :class:`InputError`.
    """
    from av_clpf.experiments.deploying import load_deployment

    json_file = _args.output_file(None if json_path is None else str(json_path))
    dep = load_deployment(Path(run_dir), scenario, domain="av")
    spec, env, policy = dep.spec, dep.env, dep.policy

    from av_clpf.worlds.grounding import GroundingConfig
    from av_clpf.worlds.sumo_loop import SumoLoopConfig, sumo_rollouts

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
    _args.write_output(json_file, result)
    return result
