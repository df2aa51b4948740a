"""``av-clpf bench``: our solvers against mdpsolver, and the end-to-end cost of the pipeline."""

from __future__ import annotations

import argparse

from av_clpf.commands import _args

HELP = "time our solvers against mdpsolver on the same MDPs"


def add_arguments(p: argparse.ArgumentParser) -> None:
    import inspect

    from av_clpf.experiments import bench

    repeats = inspect.signature(bench.run_solver_bench).parameters["repeats"].default
    p.add_argument("--json", default=None, help="also write every number to this JSON file")
    p.add_argument(
        "--repeats",
        type=int,
        default=repeats,
        help=f"timed runs per solver, the median is reported (default {repeats})",
    )
    p.add_argument(
        "--section",
        choices=("solvers", "e2e", "all"),
        default="all",
        help="solvers, end-to-end cost, or both (default %(default)s)",
    )
    p.add_argument(
        "--e2e-epochs",
        type=int,
        default=None,
        help=f"training epochs timed per domain (default {bench.E2E_EPOCHS})",
    )
    p.add_argument(
        "--e2e-episodes",
        type=_args.nonnegative(int),
        default=None,
        help=f"evaluation episodes timed per env (default {bench.EVAL_EPISODES})",
    )
    p.add_argument(
        "--cold-numba",
        action="store_true",
        help="e2e: profile the cells with an empty numba cache (compile included, as in a fresh install)",
    )


def run(args: argparse.Namespace) -> int:
    from av_clpf.experiments import bench

    json_path = _args.output_file(args.json)
    result = {}
    if args.section in ("solvers", "all"):
        result["solvers"] = bench.run_solver_bench(repeats=args.repeats)
        print(bench.format_solver_bench(result["solvers"]))
    if args.section in ("e2e", "all"):
        given = {"epochs": args.e2e_epochs, "episodes": args.e2e_episodes}
        given = {k: v for k, v in given.items() if v is not None}
        result["e2e"] = bench.run_e2e_bench(**given, cold_numba=args.cold_numba)
        print(("\n" if len(result) > 1 else "") + bench.format_e2e_bench(result["e2e"]))
    _args.write_output(json_path, result if len(result) > 1 else next(iter(result.values())))
    return 0
