"""Writing results: atomic files, checked output paths, and one writer per output directory.

* :func:`atomic_write` / :func:`write_json`: readers see the old or the complete new file, never
  half of one (temporary file in the same folder, fsync, rename).
* :func:`check_writable`, :func:`check_output_file`: bad output paths fail with one line before
  any work starts.
* :func:`hold_directory`: an OS file lock (``flock``) on ``DIR/.av-clpf.lock`` held while a batch
  or a study writes into ``DIR``. A second process is refused with one line that names the
  holder. The holder removes the file when it lets go (normal exit, error, Ctrl-C). The lock
  belongs to the open file, so it ends with its process, even on SIGKILL: a killed run leaves
  the file behind, but not the lock, and the next holder takes it over. It needs POSIX
  ``fcntl`` (Linux, macOS); elsewhere the directory is not locked.
* :func:`make_directory`, :func:`removing_new_directories`: folders a command creates are
  noted, so that a command that fails (bad input, an error, Ctrl-C) before it wrote anything
  into them leaves none behind.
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


_CREATED: list[Path] = []
"""Folders :func:`make_directory` created in this process, outermost first (see
:func:`removing_new_directories`)."""


def toml_value(value: Any) -> str:
    """A TOML literal of a bool, number, string or list of them (sweeps and scenario files the
    kit writes)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as TOML")


def make_directory(path: Path) -> Path:
    """``path.mkdir(parents=True, exist_ok=True)``, noting each folder it creates."""
    path = Path(path)
    missing = [p for p in (path, *path.parents) if not p.exists()]
    path.mkdir(parents=True, exist_ok=True)
    _CREATED.extend(reversed(missing))
    return path


@contextlib.contextmanager
def removing_new_directories() -> Iterator[None]:
    """On an exception (bad input, an error, Ctrl-C), remove the folders :func:`make_directory`
    created inside the block that are still empty, innermost first; a folder that holds anything
    stays. The CLI runs every command in this block."""
    mark = len(_CREATED)
    try:
        yield
    except BaseException:
        for folder in reversed(_CREATED[mark:]):
            with contextlib.suppress(OSError):  # not empty, or gone: keep going
                folder.rmdir()
        raise
    finally:
        del _CREATED[mark:]


def check_writable(path: Path) -> Path:
    """Create ``path`` as a directory (if needed) or raise InputError naming it."""
    path = Path(path)
    try:
        make_directory(path)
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
    f = _lock(path, out)
    try:
        f.seek(0)
        f.truncate()
        f.write(_holder_text(what or " ".join(["av-clpf", *sys.argv[1:]])) + "\n")
        f.flush()
        _HELD[key] = [f, 1]
        yield out
    finally:
        _HELD.pop(key, None)
        # Removed while still locked, then released: a process that opened the old file in between
        # finds it unlinked after taking the lock and starts over on a new one (see _lock).
        with contextlib.suppress(OSError):
            path.unlink()
        f.close()


def _lock(path: Path, out: Path) -> Any:
    """The open, flock-ed lock file ``path`` of ``out``; InputError naming the holder if another
    process holds it. A file left behind by a killed holder is not locked, so it is taken over."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no OS lock to take
        return open(path, "a+")  # noqa: SIM115  (held open for the lock's lifetime)
    while True:
        f = open(path, "a+")  # noqa: SIM115  (held open for the lock's lifetime)
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise InputError(
                f"{out} is in use by {holder}; wait for it to finish or use another --out"
            ) from None
        try:
            same = os.stat(path).st_ino == os.fstat(f.fileno()).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return f
        f.close()  # the holder removed this file as we locked it: lock the current one
