"""``av-clpf train``: Algorithm 1 for one agent, written to a run directory."""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args

HELP = "train one agent (Algorithm 1) and write a run directory"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from av_clpf.scenarios import DOMAINS

    p.add_argument("--domain", choices=DOMAINS, default=DOMAINS[0])
    p.add_argument(
        "--scenario", default=None, help="bundled name or file (default: the domain's training one)"
    )
    p.add_argument("--agent", required=True, help="ignorant, reactive, oracle, or a prior such as U(1,4)")
    _args.add_epochs(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="run directory to write")
    _args.add_human(p)


def run(args: argparse.Namespace) -> int:
    from av_clpf.core.agents import agent_prior
    from av_clpf.core.config import DeployConfig
    from av_clpf.core.training import train_agent
    from av_clpf.experiments.domains import load_environment, spec
    from av_clpf.experiments.runs import RunSpec, save_run
    from av_clpf.files import check_writable

    agent_prior(args.agent)
    human = _args.human(args, args.domain)
    cfg = _args.train_config(args, args.domain)
    scenario = args.scenario or spec(args.domain).train
    out = check_writable(Path(args.out))
    env = load_environment(args.domain, scenario, human=human)
    scenario = _args.portable(args.domain, scenario)
    result = train_agent(env, args.agent, human, cfg, args.seed)
    save_run(out, RunSpec(args.domain, scenario, args.agent, args.seed, human, cfg, DeployConfig()), result)
    for m in result.epochs:
        print(
            f"epoch {m['epoch']:2d}  I Acc {m['i_acc']:.3f}  I AUC {m['i_auc']:.3f}  C Acc {m['c_acc']:.3f}"
            f"  C F1 {m['c_f1']:.3f}  interventions {m['interventions']} ({m['intervention_rate']:.3f}/visit)"
        )
    print(f"wrote {out}/metrics.json")
    return 0
