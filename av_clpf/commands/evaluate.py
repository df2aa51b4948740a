"""``av-clpf evaluate``: a run deployed (lexicographic [-C-hat, R]) and scored on one scenario."""

from __future__ import annotations

import argparse
from pathlib import Path

from av_clpf.commands import _args

HELP = "deploy a trained run (lexicographic [-C-hat, R]) and score it"


def add_arguments(p: argparse.ArgumentParser) -> None:
    _args.add_run(p)
    _args.add_episodes(p, "evaluation episodes")
    _args.add_seed(p, "evaluation seed", default=None)
    p.add_argument("--json", default=None, help="also write the metrics to this JSON file")


def run(args: argparse.Namespace) -> int:
    from av_clpf.experiments.domains import load_environment
    from av_clpf.experiments.runs import load_run
    from av_clpf.experiments.study import evaluate_agent

    json_path = _args.output_file(args.json)
    spec, ensemble, _ = load_run(Path(args.run_dir))
    env = load_environment(spec.domain, args.scenario or spec.scenario, human=spec.human)
    seed = spec.seed if args.seed is None else args.seed
    m = evaluate_agent(env, spec.agent, ensemble, spec.deploy, args.episodes, seed)
    print(
        f"{spec.agent} on {env.name}: violations {m['violations']:.3f} ± {m['violations_ci95']:.3f}, "
        f"reward {m['reward']:.3f} ± {m['reward_ci95']:.3f}, reached the goal {m['success']:.1%} "
        f"in {m['steps']:.1f} steps (fewest violations possible {m['min_violations']:.3f}), "
        f"C Acc {m['c_acc']:.3f} (none {m['c_acc_none']:.3f}), C F1 {m['c_f1']:.3f}"
        f"  [{m['episodes']} episodes]"
    )
    _args.write_output(
        json_path, {"agent": spec.agent, "domain": spec.domain, "env": env.name, "seed": seed, **m}
    )
    return 0
