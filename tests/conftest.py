from __future__ import annotations

import contextlib
import io
import os
import signal
import warnings
from pathlib import Path
from typing import NamedTuple

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
# Two xdist workers, each with numba's (OpenMP) and torch's threads, on as few as two cores: with
# GNU OpenMP's default (spin-)waiting, a thread that waits at a parallel region's barrier burns the
# core another worker needs, and the parallel solver tests ran 10x slower. Passive waiting changes
# when a waiting thread sleeps, not the thread counts or any result. Set before numba or torch
# loads libgomp (it reads the variable once); the commands the tests start inherit it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@pytest.fixture(autouse=True, scope="session")
def _calibration_cache(tmp_path_factory):
    """Every test (and the commands it starts) reads and writes calibrations in a fresh cache,
    never the user's: what a test finds does not depend on earlier runs on this machine."""
    os.environ["AV_CLPF_CACHE"] = str(tmp_path_factory.mktemp("av-clpf-cache"))
    yield


@pytest.fixture(scope="session")
def box_train():
    import gridworld

    return gridworld.load_environment("train")


@pytest.fixture(scope="session")
def tiny_train_config():
    from av_clpf.core.config import LearnerConfig, TrainConfig

    return TrainConfig(
        epochs=2, episodes_per_epoch=30, learner=LearnerConfig(steps_per_epoch=15, ensemble_size=3)
    )


class _Done(NamedTuple):
    """What :func:`run_cli_inline` returns: the fields of a ``subprocess.CompletedProcess`` the
    tests read."""

    returncode: int
    stdout: str
    stderr: str


def run_cli_inline(*args: str, cwd: Path | None = None) -> _Done:
    """``av-clpf ARGS`` through :func:`av_clpf.cli.main` in this process: the exit status, stdout
    and stderr a subprocess would give, without a fresh interpreter's import of torch (seconds
    each). For refusals and other short commands; ``python -m av_clpf``'s own wiring is covered
    by the tests that still start a subprocess.

    Warnings are written to the captured stderr under Python's default filters, as a subprocess
    shows them (pytest would otherwise record them), so "one line on stderr" still sees them.
    """
    from av_clpf import cli

    out, err = io.StringIO(), io.StringIO()
    sigterm = signal.getsignal(signal.SIGTERM)  # main() installs its own; the worker keeps pytest's
    here = os.getcwd()
    with warnings.catch_warnings(record=True) as caught:
        warnings.resetwarnings()
        warnings.simplefilter("default")
        for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
            warnings.filterwarnings("ignore", category=category)  # ignored by default, as outside pytest
        try:
            if cwd is not None:
                os.chdir(cwd)
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    code = cli.main(list(args))
                except SystemExit as exit_:  # argparse's own errors
                    code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
        finally:
            os.chdir(here)
            signal.signal(signal.SIGTERM, sigterm)
    shown = "".join(
        warnings.formatwarning(w.message, w.category, w.filename, w.lineno, w.line) for w in caught
    )
    return _Done(code, out.getvalue(), shown + err.getvalue())


@pytest.fixture(scope="session")
def cli_inline():
    """:func:`run_cli_inline` as a fixture (tests do not import conftest)."""
    return run_cli_inline


HEAVIEST_FIRST = (
    "test_batch.py",
    "test_supervise.py",
    "test_supervise_window.py",
    "test_cli.py",
    "test_sumo_loop.py",
    "test_calibration.py",
    "test_report.py",
    "test_horizon_posterior.py",
    "test_feedback_log.py",
    "test_fidelity.py",
    "test_ensemble_distinct.py",
    "test_highway.py",
    "test_scenarios.py",
    "test_road_mdp.py",
    "test_envs.py",
)
"""Test files by measured wall time, longest first; the others follow in collection order.

pytest-xdist's ``--dist loadfile`` hands whole files to the workers in the collected order
(``--no-loadscope-reorder`` in pyproject.toml: its default orders files by their number of
tests, which sent the few long, real-time supervision tests last, to run alone on one core
while the other idled). Longest first keeps the workers busy to the end. Within a file the
order is unchanged."""


def pytest_xdist_auto_num_workers(config):
    """``-n auto``: one worker more than the cores this process may use. The supervision window's
    tests run at the human's pace and the batch interruption tests wait for cells, idle for about
    half their wall time (``tests/test_supervise*.py``: 179 s wall, 89 s of CPU); the extra
    worker runs other files meanwhile."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return cores + 1


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(HEAVIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: files stay whole
