"""``av-clpf reproduce``: a domain's rows of Tables I and II, or all of Tables I-III."""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args

HELP = "reproduce a domain's rows of Tables I and II, or all of Tables I-III"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from av_clpf.experiments.pool import EXECUTORS
    from av_clpf.scenarios import DOMAINS

    p.add_argument("domain", choices=(*DOMAINS, "all"), help="'all': both domains, Tables I-III, Fig. 2")
    p.add_argument(
        "--out", required=True, help="output directory (a study directory; 'all': a batch directory)"
    )
    _args.add_seed(p, "seed of training and evaluation, not 'all'")
    _args.add_episodes(p, "evaluation episodes per env")
    _args.add_epochs(p)
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--agent", action="append", default=None, help="restrict to these agents (repeatable)")
    from av_clpf.experiments.batch.cells import WORLD_EPISODES, WORLDS

    p.add_argument(
        "--worlds",
        nargs="*",
        choices=WORLDS,
        default=None,
        help=f"av only: also drive every deployment in these worlds (none named: {' and '.join(WORLDS)}) "
        "for Table II in the worlds and the fidelity table; the bundled sweep 'worlds' does it for "
        "'all' (default: off, it is slow)",
    )
    p.add_argument(
        "--world-episodes",
        type=_args.nonnegative(int),
        default=WORLD_EPISODES,
        help=f"episodes per agent, env and world with --worlds (default {WORLD_EPISODES})",
    )
    p.add_argument("--seeds", type=int, default=1, help="'all' only: seeds 0..N-1 (default %(default)s)")
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=EXECUTORS[0],
        help=f"'all' only: where cells run (default {EXECUTORS[0]})",
    )


def run(args: argparse.Namespace) -> int:
    from av_clpf.experiments import pool
    from av_clpf.experiments.batch.cells import WORLDS

    worlds = () if args.worlds is None else tuple(args.worlds) or WORLDS
    if worlds and args.domain != "av":
        from av_clpf.errors import InputError

        raise InputError(
            "--worlds is for 'reproduce av' (for 'all', run the bundled sweep: av-clpf batch worlds)"
        )
    if args.domain != "all":
        from av_clpf.experiments.domains import spec

        # the workers import torch and numba while this process does (pool.prestart)
        pool.prestart(args.workers, len(args.agent or spec(args.domain).agents), warm=True)
    elif args.executor == "local":
        pool.prestart(args.workers, warm=True)
    try:
        return _run(args, worlds)
    finally:
        pool.discard_prestarted()


def _run(args: argparse.Namespace, worlds: tuple[str, ...]) -> int:
    from av_clpf.experiments.reproduce import reproduce, reproduce_all

    if args.domain == "all":
        reproduce_all(Path(args.out), seeds=args.seeds, executor=args.executor, workers=args.workers)
        return 0
    reproduce(
        args.domain,
        Path(args.out),
        seed=args.seed,
        episodes=args.episodes,
        epochs=args.epochs,
        workers=args.workers,
        agents=args.agent,
        worlds=worlds,
        world_episodes=args.world_episodes,
    )
    return 0
