"""``av-clpf batch``: every cell of a sweep, each written atomically; reruns do what is missing."""

from __future__ import annotations

import argparse

HELP = "run a sweep (agents x human x seeds ...) into DIR, resumably"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from av_clpf.experiments.pool import EXECUTORS
    from av_clpf.scenarios import SWEEPS, bundled

    p.add_argument("sweep", help=f"a bundled sweep ({', '.join(bundled(SWEEPS))}) or a sweep file (.toml)")
    p.add_argument("--out", required=True, help="batch directory (one file per finished cell)")
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=EXECUTORS[0],
        help=f"where cells run (default {EXECUTORS[0]})",
    )
    p.add_argument("--address", default=None, help="existing Ray cluster (default: a local Ray instance)")
    p.add_argument("--workers", type=int, default=None, help="cells at once (default: all cores)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from av_clpf.experiments.batch import load_sweep, run_batch
    from av_clpf.scenarios import resolve_sweep

    path = resolve_sweep(args.sweep)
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
