"""``av-clpf supervise``: a person supervises the agent in a window (Algorithm 1 with a person)."""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args

HELP = "a person supervises the agent in a window (Algorithm 1 with a person)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from av_clpf.supervise.config import SessionConfig, WindowConfig

    session, window = SessionConfig(), WindowConfig()
    _args.add_domain(p)
    p.add_argument(
        "--scenario", default=None, help="bundled name or file (default: the domain's training one)"
    )
    p.add_argument(
        "--agent", default=None, help=f"learning agent (default {_args.per_domain('supervised_agent')})"
    )
    p.add_argument("--epochs", type=int, default=None, help=f"training epochs (default {session.epochs})")
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help=f"supervised episodes per epoch (default {session.episodes})",
    )
    p.add_argument(
        "--participant", default="anonymous", help="participant id written into the log (default %(default)s)"
    )
    _args.add_seed(p)
    p.add_argument("--show-model", action="store_true", help="show the learned C-hat (biases the person)")
    p.add_argument(
        "--step-seconds",
        type=float,
        default=None,
        help=f"seconds each decision is shown, {window.min_step_seconds:g} to {window.max_step_seconds:g}"
        f" (default {window.step_seconds:g})",
    )
    p.add_argument("--echo", action="store_true", help="print one line per decision as it is shown")
    p.add_argument("--out", required=True, help="run directory: feedback.jsonl, then the trained run")
    _args.add_human(p)  # the reference human: box-pushing relocates for its horizon; scoring only


def run(args: argparse.Namespace) -> int:
    from av_clpf.core.agents import agent_prior
    from av_clpf.errors import InputError
    from av_clpf.experiments.domains import load_environment, spec
    from av_clpf.supervise.config import SessionConfig, WindowConfig
    from av_clpf.supervise.session import Study, supervise

    agent = args.agent or spec(args.domain).supervised_agent
    if agent_prior(agent) is None:
        raise InputError(f"{agent}: supervise needs a learning agent (reactive or a horizon prior)")
    session, base = SessionConfig(), WindowConfig()
    epochs = session.epochs if args.epochs is None else args.epochs
    episodes = session.episodes if args.episodes is None else args.episodes
    if epochs < 1 or episodes < 1:
        raise InputError("--epochs and --episodes must be at least 1")
    low, high = base.min_step_seconds, base.max_step_seconds
    if args.step_seconds is not None and not low <= args.step_seconds <= high:
        raise InputError(f"--step-seconds must lie in [{low:g}, {high:g}], got {args.step_seconds}")
    human = _args.human(args, args.domain)
    scenario = args.scenario or spec(args.domain).train
    env = load_environment(args.domain, scenario, human=human)
    portable = _args.portable(args.domain, scenario)
    study = Study(args.domain, portable, agent, args.seed, epochs, episodes, args.participant)
    window = WindowConfig() if args.step_seconds is None else WindowConfig(step_seconds=args.step_seconds)
    supervise(study, env, human, Path(args.out), show_model=args.show_model, window=window, echo=args.echo)
    return 0
