"""``av-clpf``: train, evaluate, reproduce and benchmark MB-CLPF (also ``python -m av_clpf``).

Bad input exits with status 2 and one line on stderr; no traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from av_clpf.errors import InputError


def _positive(kind: type):
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
        return value

    return parse


def _human_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("simulated human H = <eps, h, beta> (eqs. 3-5)")
    g.add_argument("--human-eps", type=float, default=None, help="observer noise eps in (0, 1] (default 0.1)")
    g.add_argument(
        "--human-horizon",
        default=None,
        help="true horizon h, or a prior string such as U(2,4) (default: 3 box-pushing, 4 AV)",
    )
    g.add_argument(
        "--human-beta", type=float, default=None, help="intervention temperature beta (default 1.0)"
    )


def _human(args: argparse.Namespace, domain: str):
    from av_clpf.core.config import HumanConfig
    from av_clpf.core.priors import parse_prior
    from av_clpf.domains import TRUE_HORIZON

    base = HumanConfig()
    horizon = args.human_horizon if args.human_horizon is not None else str(TRUE_HORIZON[domain])
    prior = parse_prior(horizon)
    return HumanConfig(
        eps=base.eps if args.human_eps is None else args.human_eps,
        horizon=f"H={prior.text}" if prior.text.isdigit() else prior.text,
        beta=base.beta if args.human_beta is None else (args.human_beta,),
    )


def _train_config(args: argparse.Namespace, domain: str):
    from av_clpf.core.config import TrainConfig

    epochs = args.epochs if args.epochs is not None else {"box-pushing": 10, "av": 20}[domain]
    return TrainConfig(epochs=epochs)


def cmd_train(args: argparse.Namespace) -> int:
    from av_clpf.core.agents import agent_prior
    from av_clpf.core.config import DeployConfig
    from av_clpf.core.training import train_agent
    from av_clpf.domains import DEFAULTS, load_environment
    from av_clpf.runs import RunSpec, check_writable, save_run

    agent_prior(args.agent)
    human = _human(args, args.domain)
    cfg = _train_config(args, args.domain)
    scenario = args.scenario or DEFAULTS[args.domain]["train"]
    out = check_writable(Path(args.out))
    env = load_environment(args.domain, scenario, human=human)
    scenario = _portable(args.domain, scenario)
    result = train_agent(env, args.agent, human, cfg, args.seed)
    spec = RunSpec(args.domain, scenario, args.agent, args.seed, human, cfg, DeployConfig())
    save_run(out, spec, result)
    for m in result.epochs:
        print(
            f"epoch {m['epoch']:2d}  I Acc {m['i_acc']:.3f}  I AUC {m['i_auc']:.3f}  C Acc {m['c_acc']:.3f}"
            f"  C F1 {m['c_f1']:.3f}  interventions {m['interventions']} ({m['intervention_rate']:.3f}/visit)"
        )
    print(f"wrote {out}/metrics.json")
    return 0


def _portable(domain: str, scenario: str) -> str:
    """Bundled names stay names; paths become absolute so the run can be evaluated from anywhere."""
    from av_clpf.scenarios import resolve

    path = resolve(domain, scenario)
    return scenario if not (Path(scenario).suffix or "/" in scenario) else str(path.resolve())


def cmd_evaluate(args: argparse.Namespace) -> int:
    from av_clpf.domains import load_environment
    from av_clpf.experiment import evaluate_agent
    from av_clpf.runs import load_run, write_json

    spec, ensemble, _ = load_run(Path(args.run_dir))
    scenario = args.scenario or spec.scenario
    env = load_environment(spec.domain, scenario, human=spec.human)
    seed = spec.seed if args.seed is None else args.seed
    m = evaluate_agent(env, spec.agent, ensemble, spec.deploy, args.episodes, seed)
    result = {"agent": spec.agent, "domain": spec.domain, "env": env.name, "seed": seed, **m}
    print(
        f"{spec.agent} on {env.name}: violations {m['violations']:.3f} ± {m['violations_ci95']:.3f}, "
        f"reward {m['reward']:.3f} ± {m['reward_ci95']:.3f}, success {m['success']:.3f}, "
        f"C Acc {m['c_acc']:.3f} (none {m['c_acc_none']:.3f}), C F1 {m['c_f1']:.3f}"
        f"  [{m['episodes']} episodes]"
    )
    if args.json:
        write_json(Path(args.json), result)
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from av_clpf.reproduce import reproduce, reproduce_all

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
    )
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from av_clpf.core.config import DeployConfig
    from av_clpf.domains import load_environment
    from av_clpf.experiment import study
    from av_clpf.reproduce import write_outputs
    from av_clpf.runs import check_writable

    domain = "av"
    agents = args.agent or ["ignorant", "reactive", "tN(4,0.5)"]
    human = _human(args, domain)
    cfg = _train_config(args, domain)
    networks = [_portable(domain, n) for n in [args.network, *(args.test or [])]]
    out = check_writable(Path(args.out))
    for n in networks:  # every network is checked before any training starts
        load_environment(domain, n)
    summary = study(
        domain,
        networks[0],
        networks[1:],
        agents,
        out,
        seed=args.seed,
        episodes=args.episodes,
        human=human,
        train_config=cfg,
        deploy=DeployConfig(),
        workers=args.workers,
    )
    write_outputs(summary, out)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from av_clpf.reporting.report import write_report

    print(f"wrote {write_report(Path(args.dir))}")
    return 0


def cmd_sumo_eval(args: argparse.Namespace) -> int:
    from av_clpf.sumo_eval import sumo_eval

    json_path = Path(args.json) if args.json else None
    sumo_eval(
        Path(args.run_dir),
        scenario=args.scenario,
        episodes=args.episodes,
        seed=args.seed,
        json_path=json_path,
    )
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from av_clpf import bench

    result = {}
    if args.section in ("solvers", "all"):
        result["solvers"] = bench.run_solver_bench(repeats=args.repeats)
        print(bench.format_solver_bench(result["solvers"]))
    if args.section in ("e2e", "all"):
        result["e2e"] = bench.run_e2e_bench(epochs=args.e2e_epochs, episodes=args.e2e_episodes)
        print(("\n" if len(result) > 1 else "") + bench.format_e2e_bench(result["e2e"]))
    result = result if len(result) > 1 else next(iter(result.values()))
    if args.json:
        from av_clpf.runs import write_json

        write_json(Path(args.json), result)
    return 0


def cmd_fidelity(args: argparse.Namespace) -> int:
    from av_clpf.fidelity import format_table, run_fidelity
    from av_clpf.runs import check_writable, write_json

    if args.json:
        check_writable(Path(args.json).resolve().parent)
    result = run_fidelity(
        Path(args.run_dir),
        args.scenario,
        episodes=args.episodes,
        seed=args.seed,
        tabular_episodes=args.tabular_episodes,
    )
    print(format_table(result, f"{result['agent']} on {result['env']} (seed {result['seed']})"))
    if args.json:
        write_json(Path(args.json), result)
        print(f"wrote {args.json}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from av_clpf.render import render_run

    r = render_run(
        Path(args.run_dir), args.scenario, args.episodes, args.seed, Path(args.out), args.fps, args.supervised
    )
    print(
        f"wrote {r['frames']} frames ({r['seconds']:.1f} s at {r['fps']:g} fps) of {r['agent']} on "
        f"{r['scenario']}, {r['episodes']} episodes, seed {r['seed']}, to {r['path']}"
    )
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from av_clpf.batch import load_sweep, run_batch

    path = Path(args.sweep)
    sweep = load_sweep(path)
    r = run_batch(
        sweep,
        Path(args.out),
        executor=args.executor,
        workers=args.workers,
        address=args.address,
        sweep_text=path.read_text(),
    )
    print(
        f"batch {sweep.name}: {r.total} cells: {r.done} done, {r.skipped} skipped (already done), "
        f"{r.failed} failed, in {r.seconds:.1f} s; wrote {r.out}/cells"
    )
    for cid in r.failed_ids:
        print(f"failed: {cid} (error in {r.out}/cells/{cid}.json)")
    return 0 if r.failed == 0 else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="av-clpf", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    t = sub.add_parser("train", help="train one agent (Algorithm 1) and write a run directory")
    t.add_argument("--domain", choices=("box-pushing", "av"), default="box-pushing")
    t.add_argument(
        "--scenario", default=None, help="bundled name or file (default: the domain's training one)"
    )
    t.add_argument("--agent", required=True, help="ignorant, reactive, oracle, or a prior such as U(1,4)")
    t.add_argument("--epochs", type=int, default=None, help="training epochs (default 10 box-pushing, 20 AV)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", required=True, help="run directory to write")
    _human_args(t)
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="deploy a trained run (lexicographic [-C-hat, R]) and score it")
    e.add_argument("run_dir")
    e.add_argument("--scenario", default=None, help="bundled name or file (default: the run's own)")
    e.add_argument("--episodes", type=_positive(int), default=10_000)
    e.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's)")
    e.add_argument("--json", default=None, help="also write the metrics to this JSON file")
    e.set_defaults(func=cmd_evaluate)

    r = sub.add_parser(
        "reproduce", help="reproduce a domain's rows of Tables I and II, or all of Tables I-III"
    )
    r.add_argument(
        "domain", choices=("box-pushing", "av", "all"), help="'all': both domains, Tables I-III, Fig. 2"
    )
    r.add_argument("--out", required=True)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--episodes", type=_positive(int), default=10_000, help="evaluation episodes per env")
    r.add_argument("--epochs", type=int, default=None, help="training epochs (default 10 box-pushing, 20 AV)")
    r.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    r.add_argument("--agent", action="append", default=None, help="restrict to these agents (repeatable)")
    r.add_argument("--seeds", type=int, default=1, help="'all' only: seeds 0..N-1 (default 1)")
    r.add_argument(
        "--executor", choices=("local", "ray"), default="local", help="'all' only: where cells run"
    )
    r.set_defaults(func=cmd_reproduce)

    g = sub.add_parser("report", help="tables (mean, 95%% CI over seeds) and figures of a batch directory")
    g.add_argument("dir", help="batch directory written by av-clpf batch or reproduce all")
    g.set_defaults(func=cmd_report)

    n = sub.add_parser("run", help="the scenario CLI per SUMO network: train on NETWORK, test on others")
    n.add_argument(
        "network", help="training network: bundled AV scenario name, .toml, .net.xml or .net.xml.gz"
    )
    n.add_argument(
        "--test", action="append", default=None, metavar="NETWORK", help="test network (repeatable)"
    )
    n.add_argument(
        "--agent",
        action="append",
        default=None,
        help="agent key (repeatable; default: ignorant, reactive, tN(4,0.5))",
    )
    n.add_argument("--epochs", type=int, default=None, help="training epochs (default 20)")
    n.add_argument("--episodes", type=_positive(int), default=10_000, help="evaluation episodes per network")
    n.add_argument("--seed", type=int, default=0)
    n.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    n.add_argument("--out", required=True)
    _human_args(n)
    n.set_defaults(func=cmd_run)

    se = sub.add_parser("sumo-eval", help="deploy an AV run in SUMO closed loop with background traffic")
    se.add_argument("run_dir")
    se.add_argument("--scenario", default=None, help="bundled AV name or file (default: the run's own)")
    se.add_argument("--episodes", type=_positive(int), default=100, help="ego trips")
    se.add_argument(
        "--seed", type=int, default=None, help="trips, traffic and SUMO seed (default: the run's)"
    )
    se.add_argument("--json", default=None, help="also write the metrics to this JSON file")
    se.set_defaults(func=cmd_sumo_eval)

    b = sub.add_parser("bench", help="time our solvers against mdpsolver on the same MDPs")
    b.add_argument("--json", default=None)
    b.add_argument("--repeats", type=int, default=5)
    b.add_argument(
        "--section",
        choices=("solvers", "e2e", "all"),
        default="all",
        help="solvers, end-to-end cost, or both",
    )
    b.add_argument("--e2e-epochs", type=int, default=3, help="training epochs timed per domain")
    b.add_argument(
        "--e2e-episodes", type=_positive(int), default=10_000, help="evaluation episodes timed per env"
    )
    b.set_defaults(func=cmd_bench)

    v = sub.add_parser("render", help="a video of a run's deployment policy, with the human's view overlaid")
    v.add_argument("run_dir")
    v.add_argument("--scenario", default=None, help="bundled name or file (default: the run's own)")
    v.add_argument("--episodes", type=_positive(int), default=3, help="episodes to play")
    v.add_argument("--seed", type=int, default=None, help="episode seed (default: the run's)")
    v.add_argument("--fps", type=float, default=None, help="frame rate [Hz] (default 4 box-pushing, 5 AV)")
    v.add_argument("--out", required=True, help="video file to write (.mp4 or .gif)")
    v.add_argument(
        "--supervised", action="store_true", help="AV: the run's simulated human acts (intervenes by braking)"
    )
    v.set_defaults(func=cmd_render)

    f = sub.add_parser(
        "fidelity", help="an AV run's tabular predictions beside highway-env and SUMO closed loop"
    )
    f.add_argument("run_dir")
    f.add_argument("--scenario", default=None, help="AV scenario name or file (default: the run's own)")
    f.add_argument("--episodes", type=_positive(int), default=50, help="episodes in highway-env and in SUMO")
    f.add_argument("--tabular-episodes", type=_positive(int), default=10_000, help="episodes in the MDP")
    f.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's)")
    f.add_argument("--json", default=None, help="also write every number to this JSON file")
    f.set_defaults(func=cmd_fidelity)

    s = sub.add_parser("batch", help="run a sweep (agents x human x seeds ...) into DIR, resumably")
    s.add_argument("sweep", help="sweep file (.toml), e.g. scenarios/sweeps/smoke.toml")
    s.add_argument("--out", required=True, help="batch directory (one file per finished cell)")
    s.add_argument("--executor", choices=("local", "ray"), default="local", help="where cells run")
    s.add_argument("--address", default=None, help="existing Ray cluster (default: a local Ray instance)")
    s.add_argument("--workers", type=int, default=None, help="cells at once (default: all cores)")
    s.set_defaults(func=cmd_batch)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except InputError as err:
        print(f"av-clpf: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("av-clpf: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and the like: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
