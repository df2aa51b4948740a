"""``av-clpf calibrate``: measure the AV MDP's obstruction, signal and crossing dynamics in a world."""

from __future__ import annotations

import argparse

from av_clpf.commands import _args

HELP = "measure the AV MDP's dynamics (obstruction, signal, crossing) in highway-env or SUMO"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from av_clpf.road.calibration import WORLDS
    from av_clpf.road.discretize import AVConfig
    from av_clpf.worlds.calibrate import CalibrateConfig

    p.add_argument("network", help="bundled AV scenario name, scenario .toml, .net.xml or .net.xml.gz")
    p.add_argument(
        "--world",
        choices=WORLDS,
        default=AVConfig().calibration_world,
        help="the world an exploring ego drives in (default %(default)s)",
    )
    p.add_argument(
        "--periods",
        type=_args.nonnegative(int),
        default=CalibrateConfig().periods,
        help="decision periods to drive (default %(default)s)",
    )
    _args.add_seed(p, "seeds the trips, the traffic and the exploring policies")
    p.add_argument(
        "--workers",
        type=_args.nonnegative(int),
        default=None,
        help="processes (default: all cores; the calibration does not depend on it)",
    )
    p.add_argument(
        "--out",
        default=None,
        help="calibration file to write (default: the user's cache, where every command finds it by the "
        "network's content)",
    )


def run(args: argparse.Namespace) -> int:
    from av_clpf.experiments.calibration import calibrate_network
    from av_clpf.road.calibration import cache_dir
    from av_clpf.worlds.calibrate import CalibrateConfig

    out = None if args.out is None else _args.output_file(args.out)
    if args.periods < 1 or args.workers == 0:
        from av_clpf.errors import InputError

        raise InputError("--periods and --workers must be >= 1")
    explore = CalibrateConfig(periods=args.periods, workers=args.workers)
    path, cal = calibrate_network(args.network, args.world, seed=args.seed, config=explore, out=out)
    run = cal.run
    print(
        f"calibrated {args.network} in {args.world}: {run['episodes']} episodes, {run['decision_periods']} "
        f"decision periods, {run['seconds']:.1f} s"
    )
    print(f"wrote {path}" + (" (the cache)" if path.parent == cache_dir() else ""))
    return 0
