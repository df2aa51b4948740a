"""``av-clpf run``: the scenario CLI per SUMO network: train on one network, test on others."""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args

HELP = "the scenario CLI per SUMO network: train on NETWORK, test on others"
AGENTS = ("ignorant", "reactive", "tN(4,0.5)")
"""The agents ``run`` trains when ``--agent`` is not given."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from av_clpf.road.calibration import WORLDS
    from av_clpf.road.discretize import AVConfig
    from av_clpf.worlds.calibrate import CalibrateConfig

    p.add_argument(
        "network", help="training network: bundled AV scenario name, .toml, .net.xml or .net.xml.gz"
    )
    p.add_argument(
        "--test", action="append", default=None, metavar="NETWORK", help="test network (repeatable)"
    )
    p.add_argument(
        "--agent", action="append", default=None, help=f"agent key (repeatable; default: {', '.join(AGENTS)})"
    )
    _args.add_epochs(p, "av")
    _args.add_episodes(p, "evaluation episodes per network")
    _args.add_seed(p)
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--out", required=True, help="study directory to write (summary, tables, runs/)")
    g = p.add_argument_group("calibration of the MDP's dynamics (av-clpf calibrate)")
    g.add_argument(
        "--calibration",
        action="append",
        default=None,
        metavar="FILE",
        help="a calibration file, matched to its network by content (repeatable); networks without "
        "one are calibrated once into the user's cache",
    )
    g.add_argument(
        "--no-calibration",
        action="store_true",
        help="use the uncalibrated dynamics (the hand-set obstruction formula) on every network",
    )
    g.add_argument(
        "--calibration-world",
        choices=WORLDS,
        default=AVConfig().calibration_world,
        help="the world a missing calibration is measured in (default %(default)s)",
    )
    g.add_argument(
        "--calibration-periods",
        type=_args.nonnegative(int),
        default=CalibrateConfig().periods,
        help="decision periods a missing calibration drives (default %(default)s)",
    )
    _args.add_human(p, "av")


def run(args: argparse.Namespace) -> int:
    from av_clpf.core.config import DeployConfig
    from av_clpf.errors import InputError
    from av_clpf.experiments.calibration import pin_calibrations
    from av_clpf.experiments.domains import load_environment
    from av_clpf.experiments.reporting.aggregate import is_paper_setting
    from av_clpf.experiments.reproduce import write_outputs
    from av_clpf.experiments.study import env_keys, study
    from av_clpf.files import hold_directory

    domain = "av"
    human = _args.human(args, domain)
    cfg = _args.train_config(args, domain)
    networks = [_args.portable(domain, n) for n in [args.network, *(args.test or [])]]
    if args.calibration and args.no_calibration:
        raise InputError("--calibration and --no-calibration exclude each other")
    for n in networks:  # every network is checked before anything is written
        load_environment(domain, n)
    with hold_directory(Path(args.out)) as out:
        networks = pin_calibrations(
            networks,
            list(env_keys(domain, networks)),
            out,
            files=args.calibration,
            none=args.no_calibration,
            world=args.calibration_world,
            periods=max(args.calibration_periods, 1),
            seed=args.seed,
        )
        summary = study(
            domain,
            networks[0],
            networks[1:],
            args.agent or list(AGENTS),
            out,
            seed=args.seed,
            episodes=args.episodes,
            human=human,
            train_config=cfg,
            deploy=DeployConfig(),
            workers=args.workers,
        )
        # the paper's numbers sit beside ours only on the paper's networks with the paper's human
        summary["paper"] = is_paper_setting(
            {"domain": domain, "train": networks[0], "tests": networks[1:], "human": summary["human"]}
        )
        write_outputs(summary, out)
    return 0
