"""``av-clpf``: train, evaluate, reproduce and benchmark MB-CLPF (also ``python -m av_clpf``).

Each verb is one module of :mod:`av_clpf.commands` with ``HELP``, ``add_arguments(parser)`` and
``run(args) -> exit status``; this module only wires them. Bad input exits with status 2 and one
line on stderr; no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from av_clpf.errors import InputError

COMMANDS = (
    "train",
    "supervise",
    "evaluate",
    "reproduce",
    "report",
    "run",
    "calibrate",
    "sumo-eval",
    "bench",
    "render",
    "fidelity",
    "batch",
)
"""The verbs, in the order ``--help`` lists them; ``sumo-eval`` is ``av_clpf.commands.sumo_eval``."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="av-clpf", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        command = importlib.import_module(f"av_clpf.commands.{name.replace('-', '_')}")
        parser = sub.add_parser(name, help=command.HELP)
        command.add_arguments(parser)
        parser.set_defaults(func=command.run)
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
