"""``av-clpf report``: a batch directory aggregated over seeds into ``DIR/report/``."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "tables (mean, 95% CI over seeds) and figures of a batch directory"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", help="batch directory written by av-clpf batch or reproduce all")


def run(args: argparse.Namespace) -> int:
    from av_clpf.experiments.reporting.report import write_report

    print(f"wrote {write_report(Path(args.dir))}")
    return 0
