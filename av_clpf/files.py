"""Writing results: atomic files, checked output paths, and one writer per output directory.

* :func:`atomic_write` / :func:`write_json`: readers see the old or the complete new file, never
  half of one (temporary file in the same folder, fsync, rename).
* :func:`check_writable`, :func:`check_output_file`: bad output paths fail with one line before
  any work starts.
* :func:`hold_directory`: an OS file lock (``flock``) on ``DIR/.av-clpf.lock`` held while a batch
  or a study writes into ``DIR``. A second process is refused with one line that names the
  holder. The lock belongs to the open file, so it ends with its process, even on SIGKILL:
  a killed run never leaves a directory locked. It needs POSIX ``fcntl`` (Linux, macOS);
  elsewhere the directory is not locked.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from av_clpf.errors import InputError

LOCK_FILE = ".av-clpf.lock"
"""The lock file inside a locked output directory; it holds the holder's description."""


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_read_umask()
"""Mode of written files: rw as far as the umask allows (mkstemp's temporary files are 0600);
read once at import, as os.umask can only be read by setting it."""


def file_mode() -> int:
    """The mode new files get (rw as far as the umask allows)."""
    return _FILE_MODE


def atomic_write(path: Path, data: bytes | str) -> None:
    """Write a file so that readers see either the old or the complete new content."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as indented JSON, atomically."""
    atomic_write(path, json.dumps(obj, indent=2, allow_nan=True) + "\n")


def check_writable(path: Path) -> Path:
    """Create ``path`` as a directory (if needed) or raise InputError naming it."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=path, prefix=".probe", delete=True)
        probe.close()
    except OSError as err:
        raise InputError(f"{path}: cannot write there ({err.strerror or err})") from None
    return path


def check_output_file(path: Path) -> Path:
    """``path`` can be written as a file: no directory, and its folder exists or can be made."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a file path")
    check_writable(path.parent if str(path.parent) else Path("."))
    return path


_HELD: dict[Path, list[Any]] = {}
"""Directories this process holds: resolved path -> [open lock file, depth]. flock conflicts
between two open files of one process too, so a nested hold (``reproduce all`` around its
batch) counts up instead of locking again."""


def _holder_text(what: str) -> str:
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    return f"pid {os.getpid()} on {socket.gethostname()} ({what}, since {started})"


@contextlib.contextmanager
def hold_directory(out: Path, what: str | None = None) -> Iterator[Path]:
    """Hold ``out`` for this process while the block runs; InputError if another process does.

    Args:
        out: The output directory (created if needed).
        what: What holds it, for the refusal message of others (default: this command line).
    """
    out = check_writable(Path(out))
    key = out.resolve()
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield out
        finally:
            _HELD[key][1] -= 1
        return
    path = out / LOCK_FILE
    f = open(path, "a+")  # noqa: SIM115  (held open for the lock's lifetime)
    try:
        import fcntl
    except ImportError:  # not POSIX: no OS lock to take
        fcntl = None
    try:
        if fcntl is not None:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise InputError(f"{out} is in use by {holder}; wait for it to finish or use another --out") from None
    try:
        f.seek(0)
        f.truncate()
        f.write(_holder_text(what or " ".join(["av-clpf", *sys.argv[1:]])) + "\n")
        f.flush()
        _HELD[key] = [f, 1]
        yield out
    finally:
        _HELD.pop(key, None)
        f.close()  # releases the lock; the file stays (removing it would race a new holder)
