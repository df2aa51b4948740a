"""``av-clpf fidelity``: an AV run's tabular predictions beside highway-env and SUMO closed loop."""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args

HELP = "an AV run's tabular predictions beside highway-env and SUMO closed loop"
DEFAULT_EPISODES = 50
"""Episodes in each continuous world when ``--episodes`` is not given [episodes]."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    _args.add_run(p, av_only=True)
    _args.add_episodes(p, "episodes in highway-env and in SUMO", default=DEFAULT_EPISODES)
    _args.add_episodes(p, "episodes in the MDP", "--tabular-episodes")
    _args.add_seed(p, "evaluation seed", default=None)
    p.add_argument(
        "--workers",
        type=_args.nonnegative(int),
        default=None,
        help="processes (default: all cores; the numbers do not depend on it)",
    )
    p.add_argument("--json", default=None, help="also write every number to this JSON file")
    p.add_argument("--profile", action="store_true", help="also report the seconds per phase of each world")


def run(args: argparse.Namespace) -> int:
    from av_clpf.experiments.fidelity import format_profile, format_table, run_fidelity

    json_path = _args.output_file(args.json)
    result = run_fidelity(
        Path(args.run_dir),
        args.scenario,
        episodes=args.episodes,
        seed=args.seed,
        tabular_episodes=args.tabular_episodes,
        workers=args.workers,
        profile=args.profile,
    )
    print(format_table(result, f"{result['agent']} on {result['env']} (seed {result['seed']})"))
    if "profile" in result:
        print("\n" + format_profile(result["profile"]))
    if json_path is not None:
        _args.write_output(json_path, result)
        print(f"wrote {json_path}")
    return 0
