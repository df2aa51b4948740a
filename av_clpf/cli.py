"""av-clpf: train, evaluate, reproduce and benchmark MB-CLPF (also python -m av_clpf).

Each verb is one module of :mod:`av_clpf.commands` with ``HELP``, ``add_arguments(parser)`` and
``run(args) -> exit status``; this module only wires them. Bad input exits with status 2 and one
line on stderr; no traceback. A command that fails or is interrupted (Ctrl-C, SIGTERM) leaves no
lock file and no output folder it created and wrote nothing into
(:func:`av_clpf.files.removing_new_directories`). The first line of this docstring is the
``--help`` description (plain text: argparse shows it as it is).
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

from av_clpf.errors import InputError
from av_clpf.files import removing_new_directories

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


class Terminated(Exception):
    """SIGTERM arrived: unwound like Ctrl-C, so that locks and empty new folders are removed."""


def _terminate(signum: int, frame: object) -> None:
    raise Terminated


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="av-clpf", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        command = importlib.import_module(f"av_clpf.commands.{name.replace('-', '_')}")
        parser = sub.add_parser(name, help=command.HELP.replace("%", "%%"), description=command.HELP)
        command.add_arguments(parser)
        parser.set_defaults(func=command.run)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _terminate)
    try:
        with removing_new_directories():
            return int(args.func(args) or 0)
    except InputError as err:
        print(f"av-clpf: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("av-clpf: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("av-clpf: terminated", file=sys.stderr)
        return 143
    except BrokenPipeError:  # output piped into `head` and the like: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
