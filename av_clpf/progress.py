"""The one progress display of the kit: a tqdm bar on a terminal, plain lines (or nothing) in logs.

Every long loop (training epochs, a study's agents, a batch's cells, SUMO episodes, a report's
studies) goes through :class:`Progress`, so whether anything is drawn is decided in one place:
a bar only when stderr is a terminal, and in CI logs either one plain line per finished item
(``lines=True``) or silence.
"""

from __future__ import annotations

import sys
from types import TracebackType
from typing import Any


def on_terminal() -> bool:
    """Whether stderr is a terminal (bars are drawn only there)."""
    return sys.stderr.isatty()


class Progress:
    """Progress over ``total`` items, labelled ``desc``.

    Args:
        total: Items to do [items].
        desc: Label of the bar and prefix of plain lines.
        show: Draw the bar (default: only on a terminal). ``False`` silences the bar; plain lines
            still follow ``lines``.
        lines: Off a terminal, print one line per :meth:`advance` that carries a message.
        initial: Items already done (a resumed batch) [items].
        leave: Keep the finished bar on screen.
    """

    def __init__(
        self,
        total: int,
        desc: str,
        *,
        show: bool | None = None,
        lines: bool = False,
        initial: int = 0,
        leave: bool = True,
    ) -> None:
        self.desc = desc
        self.tty = on_terminal()
        self.lines = lines and not self.tty
        self.bar: Any = None
        if self.tty if show is None else show:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, leave=leave, dynamic_ncols=True)

    def advance(self, n: int = 1, message: str | None = None) -> None:
        """Count ``n`` more items done; off a terminal, ``message`` becomes a plain line."""
        if self.bar is not None:
            self.bar.update(n)
        if message is not None and self.lines:
            self.log(message)

    def postfix(self, text: str | None = None, *, refresh: bool = True, **values: Any) -> None:
        """Show ``text`` (or ``key=value`` pairs) after the bar; nothing off a terminal."""
        if self.bar is None:
            return
        if text is not None:
            self.bar.set_postfix_str(text, refresh=refresh)
        else:
            self.bar.set_postfix(refresh=refresh, **values)

    def log(self, message: str) -> None:
        """A line on stderr that does not break the bar."""
        line = f"[av-clpf] {self.desc}: {message}"
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        else:
            print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
