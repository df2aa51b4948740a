"""Numba's first compile, ahead of the work: every kernel a learner's cell runs, called once on
a tiny MDP and a tiny occupancy (compiled, or loaded from numba's on-disk cache).

:func:`warm_worker` is what a pool worker runs before its first task
(:func:`av_clpf.experiments.pool.make_pool` with ``warm``); ``av-clpf bench --cold-numba`` times
all of :data:`WARM_UNITS`, serial and parallel builds.
"""

from __future__ import annotations

import hashlib
import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np


def _tiny_mdp():
    """A three-state MDP that every solver kernel accepts (the warm-ups' input)."""
    from av_clpf.core.mdp import from_dense

    t = np.zeros((3, 2, 3))
    t[0, 0, 1] = t[0, 1, 0] = t[1, :, 2] = t[2, :, 2] = 1.0
    return from_dense(t, -np.ones((3, 2)), terminal=np.array([False, False, True]))


def _warm_chain(parallel: bool) -> None:
    from av_clpf.core.solvers import _Workspace

    ws = _Workspace(_tiny_mdp(), parallel=parallel)
    ws.policy[:] = 0
    ws.evaluate_chain(np.zeros(3))


def _warm_goal(parallel: bool) -> None:
    from av_clpf.core.solvers import goal_reach

    goal_reach(_tiny_mdp())


def _warm_solve(parallel: bool) -> None:
    from av_clpf.core.solvers import policy_evaluation, solve

    mdp = _tiny_mdp()
    solve(mdp, parallel=parallel)
    policy_evaluation(mdp, np.zeros(3, np.int64), parallel=parallel)


def _warm_lexicographic(parallel: bool) -> None:
    from av_clpf.core import _kernels
    from av_clpf.core.solvers import lexicographic_ssp

    mdp = _tiny_mdp()
    lexicographic_ssp(mdp, [mdp.rewards, mdp.rewards], [0.0])
    if parallel:
        tr = mdp.transitions
        args = (tr.successors, tr.probabilities, tr.width, mdp.rewards, mdp.action_mask, mdp.terminal)
        _kernels.q_values(*args, 1.0, np.zeros(3), np.empty((3, 2)))


def _warm_noisy_or(parallel: bool) -> None:
    """The ensemble's noisy-or kernels (serial builds only), forward and backward, on a 2 x 2
    occupancy."""
    import scipy.sparse as sp
    import torch

    from av_clpf.core.ensemble import _Occupancy

    occupancy = _Occupancy([sp.csr_matrix(np.array([[0.5, 0.0], [0.2, 0.3]]))], np.array([1]))
    c = torch.full((1, 2), 0.5, requires_grad=True)
    log_p0, cv = occupancy.noisy_or(c, torch.ones(1, requires_grad=True))
    (log_p0.sum() + cv.sum()).backward()


WARM_UNITS: tuple[tuple[str, Callable[[bool], None]], ...] = (
    ("chain", _warm_chain),  # the exact evaluation's chain_values and its dense solve: ~4.7 s cold
    ("lexicographic", _warm_lexicographic),  # q_values, both signatures
    ("solve", _warm_solve),  # bellman, policy_rows, sweep, valid_min: ~3.1 s
    ("goal", _warm_goal),  # reverse_bfs: ~1.6 s
    ("noisy-or", _warm_noisy_or),  # ~0.8 s
)
"""The numba kernels a learner's cell runs, in units that each compile (or load from numba's
on-disk cache) a few of them; each unit's cold compile time measured on this machine's 2 cores."""


def warm_worker(slot: int) -> None:
    """A pool worker's share of the serial kernels' first compile (the only builds a one-thread
    worker runs, :func:`av_clpf.core.solvers._parallel`).

    Worker ``slot`` takes :data:`WARM_UNITS` from the front when even, from the back when odd,
    each under a file lock of its own: a worker that reaches a unit the other holds waits for
    it and loads what it wrote instead of compiling it again. From a cold cache the two workers
    of ``reproduce box-pushing`` each spent ~10 s compiling the same kernels; split, ~5.5 s.
    With the cache warm each unit only loads (0.3-0.4 s in all, paid by the first task anyway).
    """
    import fcntl

    units = WARM_UNITS if slot % 2 == 0 else WARM_UNITS[::-1]
    locks = _lock_directory()
    for name, unit in units:
        fd = os.open(locks / name, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            unit(False)
        finally:
            os.close(fd)  # releases the lock


def lock_path() -> Path:
    """Where :func:`_lock_directory` keeps this install's locks, under the temporary directory."""
    tag = hashlib.sha1(str(Path(__file__).resolve().parent).encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / f"av-clpf-numba-{os.getuid()}-{tag}"


def _lock_directory() -> Path:
    """This user's directory of warm-up locks, one per install (private: mode 0700, owned by the
    user, not a link; anything else raises and the worker skips its warm-up)."""
    path = lock_path()
    try:
        path.mkdir(mode=0o700)
    except FileExistsError:
        pass
    st = os.lstat(path)
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise PermissionError(f"{path} is not a private directory of this user")
    return path
