"""Errors that the CLI reports as one line with exit status 2 (never a traceback)."""

from __future__ import annotations


class InputError(Exception):
    """Bad user input: a malformed map or network, an unknown agent key, a bad prior string.

    The message must name what is wrong and where (file, line, column when known).
    """
