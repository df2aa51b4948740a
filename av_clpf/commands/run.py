"""``av-clpf run``: the scenario CLI per SUMO network: train on one network, test on others."""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args

HELP = "the scenario CLI per SUMO network: train on NETWORK, test on others"
AGENTS = ("ignorant", "reactive", "tN(4,0.5)")
"""The agents ``run`` trains when ``--agent`` is not given."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "network", help="training network: bundled AV scenario name, .toml, .net.xml or .net.xml.gz"
    )
    p.add_argument(
        "--test", action="append", default=None, metavar="NETWORK", help="test network (repeatable)"
    )
    p.add_argument(
        "--agent", action="append", default=None, help=f"agent key (repeatable; default: {', '.join(AGENTS)})"
    )
    _args.add_epochs(p)
    _args.add_episodes(p, "evaluation episodes per network")
    _args.add_seed(p)
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--out", required=True, help="study directory to write (summary, tables, runs/)")
    _args.add_human(p)


def run(args: argparse.Namespace) -> int:
    from av_clpf.core.config import DeployConfig
    from av_clpf.experiments.domains import load_environment
    from av_clpf.experiments.reporting.aggregate import is_paper_setting
    from av_clpf.experiments.reproduce import write_outputs
    from av_clpf.experiments.study import study
    from av_clpf.files import hold_directory

    domain = "av"
    human = _args.human(args, domain)
    cfg = _args.train_config(args, domain)
    networks = [_args.portable(domain, n) for n in [args.network, *(args.test or [])]]
    with hold_directory(Path(args.out)) as out:
        for n in networks:  # every network is checked before any training starts
            load_environment(domain, n)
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
