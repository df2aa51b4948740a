"""Where cells run: inline, in local processes, or as Ray tasks.

Every executor runs :func:`~av_clpf.experiments.batch.cells.compute_cell` on cell keys and hands the
outcomes back to the driver, which writes them. An executor keeps at most ``slots`` cells in
flight, so that stopping it (Ctrl-C) leaves nothing queued, and "running" is exact.

* ``InlineExecutor``: in this process, one cell at a time (``--workers 1``).
* ``LocalExecutor``: a ``spawn`` process pool. Workers ignore SIGINT (the driver stops them)
  and exit when the driver dies (even by SIGKILL), so no orphan keeps computing.
* ``RayExecutor``: one Ray task per cell, on a local Ray instance or an existing cluster.
  ``ray`` is imported here only, when this executor is built.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Any

from av_clpf.errors import InputError
from av_clpf.experiments.batch.cells import compute_cell, failed_cell

EXECUTORS = ("local", "ray")
"""Executor names of ``av-clpf batch --executor``."""
WORKER_NUMBA_THREADS = 1
"""Numba threads per worker: cells run side by side, one core each."""
PARENT_POLL = 0.5
"""How often a local worker checks that the driver is still alive [s]."""
STOP_TIMEOUT = 5.0
"""How long stopping waits for each terminated worker to exit [s]."""
RAY_EXTRA = "--executor ray needs the optional extra: pip install 'av-clpf[ray]'"

Outcome = dict[str, Any]


class InlineExecutor:
    """Cells in this process, one at a time."""

    name = "inline"
    slots = 1

    def __init__(self) -> None:
        self._queue: list[dict] = []

    def submit(self, key: dict) -> None:
        self._queue.append(key)

    @property
    def running(self) -> int:
        return len(self._queue)

    def next_done(self, timeout: float) -> list[Outcome]:
        if not self._queue:
            return []
        # Numba's thread count is left alone: one cell at a time may use every core.
        return [compute_cell(self._queue.pop(0), numba_threads=0)]

    def stop(self) -> None:
        self._queue.clear()

    def close(self) -> None:
        self.stop()


def _worker_init(parent: int) -> None:
    """Local worker setup: the driver handles Ctrl-C; exit as soon as the driver is gone."""
    from tqdm import tqdm

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # tqdm's default lock is a multiprocessing semaphore that a terminated worker would leave to
    # the resource tracker ("leaked semaphore objects"); a worker runs one cell at a time.
    tqdm.set_lock(threading.RLock())

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="av-clpf-parent-watch").start()


class LocalExecutor:
    """Cells in ``workers`` spawned processes."""

    name = "local"

    def __init__(self, workers: int) -> None:
        self.slots = max(1, workers)
        self._pool = self._new_pool()
        self._futures: dict[Future, dict] = {}

    def _new_pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=self.slots,
            mp_context=get_context("spawn"),
            initializer=_worker_init,
            initargs=(os.getpid(),),
        )

    def submit(self, key: dict) -> None:
        self._futures[self._pool.submit(compute_cell, key, WORKER_NUMBA_THREADS)] = key

    @property
    def running(self) -> int:
        return len(self._futures)

    def next_done(self, timeout: float) -> list[Outcome]:
        if not self._futures:
            return []
        done, _ = wait(self._futures, timeout=timeout, return_when=FIRST_COMPLETED)
        out = []
        broken = False
        for fut in done:
            key = self._futures.pop(fut)
            try:
                out.append(fut.result())
            except BrokenProcessPool as err:  # a worker died (killed, out of memory)
                broken = True
                out.append({"cell": failed_cell(key, err), "run": {}})
            except Exception as err:
                out.append({"cell": failed_cell(key, err), "run": {}})
        if broken:
            for key in list(self._futures.values()):
                err = RuntimeError("the process pool broke while this cell was running")
                out.append({"cell": failed_cell(key, err), "run": {}})
            self._futures.clear()
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
        return out

    def stop(self) -> None:
        """Cancel everything and terminate the workers (their cells are lost, never half-written)."""
        for fut in self._futures:
            fut.cancel()
        self._futures.clear()
        processes = list(getattr(self._pool, "_processes", {}).values())
        for p in processes:
            p.terminate()
        for p in processes:
            p.join(timeout=STOP_TIMEOUT)
        # The pool notices its dead workers and releases its queues (no leaked semaphores).
        self._pool.shutdown(wait=True, cancel_futures=True)

    def close(self) -> None:
        self._pool.shutdown(wait=True)


class RayExecutor:
    """One Ray task per cell, on a local Ray instance (``address`` None) or an existing cluster."""

    name = "ray"

    def __init__(self, workers: int | None, address: str | None) -> None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise InputError(RAY_EXTRA) from None
        self._ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if not address:
                kwargs["num_cpus"] = workers or os.cpu_count() or 1
            try:
                ray.init(address=address or None, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                raise InputError(f"--address {address}: cannot connect to Ray ({err})") from None
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.slots = max(1, min(workers, cpus) if workers else cpus)
        self._remote = ray.remote(num_cpus=1)(compute_cell)
        self._refs: dict[Any, dict] = {}

    def submit(self, key: dict) -> None:
        self._refs[self._remote.remote(key, WORKER_NUMBA_THREADS)] = key

    @property
    def running(self) -> int:
        return len(self._refs)

    def next_done(self, timeout: float) -> list[Outcome]:
        if not self._refs:
            return []
        ready, _ = self._ray.wait(list(self._refs), num_returns=1, timeout=timeout)
        out = []
        for ref in ready:
            key = self._refs.pop(ref)
            try:
                out.append(self._ray.get(ref))
            except Exception as err:  # the task or its worker failed outside compute_cell
                out.append({"cell": failed_cell(key, err), "run": {}})
        return out

    def stop(self) -> None:
        for ref in self._refs:
            try:
                self._ray.cancel(ref, force=True)
            except Exception:  # already finished or gone: nothing to cancel
                pass
        self._refs.clear()
        self.close()

    def close(self) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()


def check_executor(executor: str, workers: int | None, address: str | None) -> None:
    """InputError on a bad executor setting (checked before a batch touches its directory)."""
    if executor not in EXECUTORS:
        raise InputError(f"unknown executor {executor!r}; expected one of {', '.join(EXECUTORS)}")
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if address and executor != "ray":
        raise InputError("--address needs --executor ray")


def make_executor(
    executor: str, workers: int | None, address: str | None, cells: int
) -> InlineExecutor | LocalExecutor | RayExecutor:
    """The executor named ``executor`` for ``cells`` cells to compute."""
    check_executor(executor, workers, address)
    if executor == "ray":
        return RayExecutor(workers, address)
    n = min(workers or os.cpu_count() or 1, max(cells, 1))
    return InlineExecutor() if n <= 1 else LocalExecutor(n)
