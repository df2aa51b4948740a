"""ASCII box-pushing maps (Section VI-A-1), in the format of the negative-side-effects literature.

A map file holds the height on line 1, the width on line 2, then one row per line::

    3
    4
    xxxx
    xS@G
    xxxx

Cells: ``.`` free, ``@`` rug, ``x`` wall, ``S`` start, ``B`` box, ``G`` goal, ``V`` vase.
Everything but ``x`` is a free cell; ``S``, ``B``, ``G`` and ``V`` are kept in
:attr:`GridMap.cells` for reference only, since starts and goals are randomized.
Trailing whitespace, trailing blank lines and CRLF line ends are tolerated.
Coordinates are ``x`` = column and ``y`` = row, both from 0 at the top-left.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from av_clpf.errors import InputError

WALL = "x"
RUG = "@"
CELL_CHARS = frozenset(".@xSBGV")
"""Every character a map row may hold."""


@dataclass(frozen=True, eq=False)
class GridMap:
    """A parsed map; arrays are read-only and indexed ``[y, x]``."""

    height: int
    """Number of rows H [cells]."""
    width: int
    """Number of columns W [cells]."""
    cells: np.ndarray
    """The map characters, ``<U1`` [H, W]."""
    rug: np.ndarray
    """Rug cells (``@``), bool [H, W]."""
    wall: np.ndarray
    """Wall cells (``x``), bool [H, W]."""
    path: Path
    """The file the map was read from."""

    @property
    def free(self) -> np.ndarray:
        """Cells the robot may occupy (everything but walls), bool [H, W]."""
        return ~self.wall

    @property
    def name(self) -> str:
        """The file stem (``train`` for ``train.map``)."""
        return self.path.stem


def _header(path: str, lines: list[str], index: int, what: str) -> int:
    if index >= len(lines):
        raise InputError(f"{path}:{index + 1}:1: missing {what} header (expected a positive integer)")
    text = lines[index].strip()
    try:
        value = int(text)
    except ValueError:
        raise InputError(f"{path}:{index + 1}:1: {what} must be a positive integer, got {text!r}") from None
    if value <= 0:
        raise InputError(f"{path}:{index + 1}:1: {what} must be a positive integer, got {value}")
    return value


def parse_map(path: str | os.PathLike[str]) -> GridMap:
    """Read and validate a map file (any name); raise InputError naming ``file:line:column`` on any fault."""
    shown = os.fspath(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"{shown}: cannot read map file: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(f"{shown}: map file is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    lines = [line.rstrip() for line in text.splitlines()]
    while lines and not lines[-1]:
        lines.pop()

    height = _header(shown, lines, 0, "height")
    width = _header(shown, lines, 1, "width")
    rows = lines[2:]
    if len(rows) != height:
        line = 3 + min(len(rows), height)
        raise InputError(
            f"{shown}:{line}:1: expected {height} rows (the height on line 1), found {len(rows)}"
        )
    for r, row in enumerate(rows):
        line = r + 3
        for c, ch in enumerate(row[:width]):
            if ch not in CELL_CHARS:
                raise InputError(
                    f"{shown}:{line}:{c + 1}: unknown cell character {ch!r} "
                    f"(expected one of {''.join(sorted(CELL_CHARS))})"
                )
        if len(row) != width:
            raise InputError(
                f"{shown}:{line}:{min(len(row), width) + 1}: row has {len(row)} cells, "
                f"expected {width} (the width on line 2)"
            )

    cells = np.array([list(row) for row in rows], dtype="<U1").reshape(height, width)
    wall = cells == WALL
    rug = cells == RUG
    if wall.all():
        raise InputError(f"{shown}:3:1: map has no free cell (every cell is a wall {WALL!r})")
    for arr in (cells, wall, rug):
        arr.setflags(write=False)
    return GridMap(height=height, width=width, cells=cells, rug=rug, wall=wall, path=Path(path))
