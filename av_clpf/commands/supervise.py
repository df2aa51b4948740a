"""``av-clpf supervise``: a person supervises the agent in a window (Algorithm 1 with a person)."""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args

HELP = "a person supervises the agent in a window (Algorithm 1 with a person)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from av_clpf.scenarios import DOMAINS

    p.add_argument("--domain", choices=DOMAINS, default=DOMAINS[0])
    p.add_argument(
        "--scenario", default=None, help="bundled name or file (default: the domain's training one)"
    )
    p.add_argument(
        "--agent", default=None, help=f"learning agent (default {_args.per_domain('supervised_agent')})"
    )
    p.add_argument("--epochs", type=int, default=None, help="training epochs (default 5)")
    p.add_argument("--episodes", type=int, default=None, help="supervised episodes per epoch (default 10)")
    p.add_argument("--participant", default="anonymous", help="participant id written into the log")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--show-model", action="store_true", help="show the learned C-hat (biases the person)")
    p.add_argument(
        "--step-seconds", type=float, default=None, help="seconds each decision is shown (default 1.5)"
    )
    p.add_argument("--echo", action="store_true", help="print one line per decision as it is shown")
    p.add_argument("--out", required=True, help="run directory: feedback.jsonl, then the trained run")
    _args.add_human(p)  # the reference human: box-pushing relocates for its horizon; scoring only


def run(args: argparse.Namespace) -> int:
    from av_clpf.core.agents import agent_prior
    from av_clpf.errors import InputError
    from av_clpf.experiments.domains import load_environment, spec
    from av_clpf.supervise.session import DEFAULT_EPISODES, DEFAULT_EPOCHS, Study, supervise
    from av_clpf.supervise.window import WindowConfig

    agent = args.agent or spec(args.domain).supervised_agent
    if agent_prior(agent) is None:
        raise InputError(f"{agent}: supervise needs a learning agent (reactive or a horizon prior)")
    epochs = DEFAULT_EPOCHS if args.epochs is None else args.epochs
    episodes = DEFAULT_EPISODES if args.episodes is None else args.episodes
    if epochs < 1 or episodes < 1:
        raise InputError("--epochs and --episodes must be at least 1")
    if args.step_seconds is not None and not 0.1 <= args.step_seconds <= 20:
        raise InputError(f"--step-seconds must lie in [0.1, 20], got {args.step_seconds}")
    human = _args.human(args, args.domain)
    scenario = args.scenario or spec(args.domain).train
    env = load_environment(args.domain, scenario, human=human)
    portable = _args.portable(args.domain, scenario)
    study = Study(args.domain, portable, agent, args.seed, epochs, episodes, args.participant)
    window = WindowConfig() if args.step_seconds is None else WindowConfig(step_seconds=args.step_seconds)
    supervise(study, env, human, Path(args.out), show_model=args.show_model, window=window, echo=args.echo)
    return 0
