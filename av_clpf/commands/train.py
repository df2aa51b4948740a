"""``av-clpf train``: Algorithm 1 for one agent, written to a run directory.

The feedback comes from the simulated human (eqs. 3-5), optionally logged (``--log-feedback``),
or from feedback logs (``--feedback FILE ...``, :mod:`av_clpf.experiments.offline`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args

HELP = "train one agent (Algorithm 1) and write a run directory"


def add_arguments(p: argparse.ArgumentParser) -> None:
    _args.add_domain(p)
    p.add_argument(
        "--scenario", default=None, help="bundled name or file (default: the domain's training one)"
    )
    p.add_argument("--agent", required=True, help="ignorant, reactive, oracle, or a prior such as U(1,4)")
    _args.add_epochs(p)
    _args.add_seed(p)
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument(
        "--feedback",
        nargs="+",
        metavar="FILE",
        default=None,
        help="learn from these feedback logs (feedback.jsonl) instead of collecting feedback",
    )
    p.add_argument(
        "--log-feedback",
        action="store_true",
        help="also write the simulated human's feedback to RUN_DIR/feedback.jsonl",
    )
    _args.add_human(p)


def run(args: argparse.Namespace) -> int:
    from av_clpf.core.agents import agent_prior
    from av_clpf.core.config import DeployConfig
    from av_clpf.core.training import train_agent
    from av_clpf.errors import InputError
    from av_clpf.experiments.domains import load_environment, spec
    from av_clpf.experiments.runs import RunSpec, save_run
    from av_clpf.files import check_writable

    agent_prior(args.agent)
    if args.feedback and args.log_feedback:
        raise InputError("--feedback learns from logs and --log-feedback writes one: give one of them")
    human = _args.human(args, args.domain)
    cfg = _args.train_config(args, args.domain)
    scenario = args.scenario or spec(args.domain).train
    out = check_writable(Path(args.out))
    env = load_environment(args.domain, scenario, human=human)
    scenario = _args.portable(args.domain, scenario)
    source, writer = None, None
    if args.feedback:
        from av_clpf.experiments.offline import log_source

        source, cfg = log_source(args.feedback, env, args.domain, human, cfg, args.epochs, out)
    elif args.log_feedback:
        from av_clpf.experiments.offline import simulated_log_source

        source, writer = simulated_log_source(env, args.domain, human, cfg, args.seed, out)
    try:
        result = train_agent(env, args.agent, human, cfg, args.seed, source=source)
    finally:
        if writer is not None:
            writer.close()
    save_run(out, RunSpec(args.domain, scenario, args.agent, args.seed, human, cfg, DeployConfig()), result)
    for m in result.epochs:
        print(
            f"epoch {m['epoch']:2d}  I Acc {m['i_acc']:.3f}  I AUC {m['i_auc']:.3f}  C Acc {m['c_acc']:.3f}"
            f"  C F1 {m['c_f1']:.3f}  interventions {m['interventions']} ({m['intervention_rate']:.3f}/visit)"
        )
    print(f"wrote {out}/metrics.json")
    return 0
