"""The one process-pool engine: a function run on many inputs, inline, in local processes or on Ray.

A study's agents (:func:`av_clpf.experiments.study.run_jobs`) and a batch's cells
(:func:`av_clpf.experiments.batch.run_batch`) both go through :func:`run_tasks`. A pool keeps at
most ``slots`` tasks in flight, so that stopping it (Ctrl-C) leaves nothing queued, and "running"
is exact. Each task runs with a fixed seed of its own, so no number depends on the pool, the
worker count or the order.

* :class:`InlinePool`: in this process, one task at a time (``--workers 1``); numba keeps every
  core.
* :class:`LocalPool`: a ``spawn`` process pool. Workers run numba on one core each, ignore SIGINT
  (the driver stops them) and exit when the driver dies (even by SIGKILL), so no orphan keeps
  computing.
* :class:`RayPool`: one Ray task per input, on a local Ray instance or an existing cluster.
  ``ray`` is imported here only, when this pool is built.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

from av_clpf.errors import InputError

EXECUTORS = ("local", "ray")
"""Executor names of ``av-clpf batch --executor``."""
WORKER_NUMBA_THREADS = 1
"""Numba threads per worker: tasks run side by side, one core each."""
PARENT_POLL = 0.5
"""How often a local worker checks that the driver is still alive [s]."""
STOP_TIMEOUT = 5.0
"""How long stopping waits for each terminated worker to exit [s]."""
RAY_EXTRA = "--executor ray needs the optional extra: pip install 'av-clpf[ray]'"

Task = Callable[[Any], Any]
"""What a pool runs: a module-level function of one picklable argument."""


@dataclass(frozen=True)
class Done:
    """One finished task: its tag and its value, or the error that stopped it."""

    tag: Any
    value: Any = None
    error: BaseException | None = None


class InlinePool:
    """Tasks in this process, one at a time."""

    name = "inline"
    slots = 1

    def __init__(self, fn: Task) -> None:
        self.fn = fn
        self._queue: list[tuple[Any, Any]] = []

    def submit(self, tag: Any, arg: Any) -> None:
        self._queue.append((tag, arg))

    @property
    def running(self) -> int:
        return len(self._queue)

    def next_done(self, timeout: float) -> list[Done]:
        if not self._queue:
            return []
        tag, arg = self._queue.pop(0)
        try:
            return [Done(tag, self.fn(arg))]
        except Exception as err:
            return [Done(tag, error=err)]

    def stop(self) -> None:
        self._queue.clear()

    def close(self) -> None:
        self.stop()


def _one_core() -> None:
    import numba

    numba.set_num_threads(WORKER_NUMBA_THREADS)


def _worker_init(parent: int, slots: Any = None) -> None:
    """Local worker setup: one numba thread; the driver handles Ctrl-C; exit once the driver is
    gone. With ``slots`` (a shared counter that numbers the workers), this worker also takes its
    share of the numba kernels' compile before its first task
    (:func:`av_clpf.core.warmup.warm_worker`)."""
    from tqdm import tqdm

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # tqdm's default lock is a multiprocessing semaphore that a terminated worker would leave to
    # the resource tracker ("leaked semaphore objects"); a worker runs one task at a time.
    tqdm.set_lock(threading.RLock())
    _one_core()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="av-clpf-parent-watch").start()
    if slots is not None:
        from av_clpf.core.warmup import warm_worker

        with slots.get_lock():
            slot = slots.value
            slots.value += 1
        try:
            warm_worker(slot)
        except Exception as err:  # only a head start: the tasks compile what they need themselves
            print(f"av-clpf: numba warm-up skipped ({type(err).__name__}: {err})", file=sys.stderr)


class LocalPool:
    """Tasks in ``workers`` spawned processes."""

    name = "local"

    def __init__(self, fn: Task, workers: int, warm: bool = False) -> None:
        self.fn = fn
        self.slots = max(1, workers)
        self._warm = warm
        self._pool = self._new_pool()
        self._futures: dict[Future, Any] = {}

    def _new_pool(self) -> ProcessPoolExecutor:
        context = get_context("spawn")
        slots = context.Value("i", 0) if self._warm else None
        return ProcessPoolExecutor(
            max_workers=self.slots,
            mp_context=context,
            initializer=_worker_init,
            initargs=(os.getpid(), slots),
        )

    def submit(self, tag: Any, arg: Any) -> None:
        self._futures[self._pool.submit(self.fn, arg)] = tag

    def spawn(self) -> None:
        """Start every worker now (the executor starts one per submitted task): one no-op each,
        not counted as running."""
        for _ in range(self.slots):
            self._pool.submit(_ready)

    @property
    def running(self) -> int:
        return len(self._futures)

    def next_done(self, timeout: float) -> list[Done]:
        if not self._futures:
            return []
        done, _ = wait(self._futures, timeout=timeout, return_when=FIRST_COMPLETED)
        out = []
        broken = False
        for fut in done:
            tag = self._futures.pop(fut)
            try:
                out.append(Done(tag, fut.result()))
            except BrokenProcessPool as err:  # a worker died (killed, out of memory)
                broken = True
                out.append(Done(tag, error=err))
            except Exception as err:
                out.append(Done(tag, error=err))
        if broken:
            for tag in list(self._futures.values()):
                out.append(
                    Done(tag, error=RuntimeError("the process pool broke while this task was running"))
                )
            self._futures.clear()
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
        return out

    def stop(self) -> None:
        """Cancel everything and terminate the workers (their tasks are lost, never half-written)."""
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
        """Shut the pool down once its tasks are done: idle workers are terminated, not waited
        for. Their interpreters' exit (torch, numba and the cells' data loaded) took 0.96 s for
        two workers that had only warmed numba, against 0.05 s terminated; in ``reproduce
        box-pushing`` the last cell to the first table went from 3.7 s to 2.4 s."""
        if self._futures:
            self._pool.shutdown(wait=True)
        else:
            self.stop()


def _ready() -> None:
    """What a worker started ahead of its tasks runs first (:meth:`LocalPool.spawn`)."""


def _ray_task(fn: Task, arg: Any) -> Any:
    _one_core()
    return fn(arg)


class RayPool:
    """One Ray task per input, on a local Ray instance (``address`` None) or an existing cluster."""

    name = "ray"

    def __init__(self, fn: Task, workers: int | None, address: str | None) -> None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise InputError(RAY_EXTRA) from None
        self.fn = fn
        self._ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            # Ray runs its workers at niceness 15: next to any other process on the machine the
            # cells starved (the Ray test of the suite took 240-380 s beside the other test
            # workers, 11 s alone). The cells are the job; run them at the driver's priority.
            os.environ.setdefault("RAY_worker_niceness", "0")
            kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
            if not address:
                kwargs["num_cpus"] = workers or os.cpu_count() or 1
            try:
                ray.init(address=address or None, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                raise InputError(f"--address {address}: cannot connect to Ray ({err})") from None
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.slots = max(1, min(workers, cpus) if workers else cpus)
        self._remote = ray.remote(num_cpus=1)(_ray_task)
        self._refs: dict[Any, Any] = {}

    def submit(self, tag: Any, arg: Any) -> None:
        self._refs[self._remote.remote(self.fn, arg)] = tag

    @property
    def running(self) -> int:
        return len(self._refs)

    def next_done(self, timeout: float) -> list[Done]:
        if not self._refs:
            return []
        ready, _ = self._ray.wait(list(self._refs), num_returns=1, timeout=timeout)
        out = []
        for ref in ready:
            tag = self._refs.pop(ref)
            try:
                out.append(Done(tag, self._ray.get(ref)))
            except Exception as err:  # the task or its worker failed
                out.append(Done(tag, error=err))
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


Pool = InlinePool | LocalPool | RayPool


def check_executor(executor: str, workers: int | None, address: str | None) -> None:
    """InputError on a bad executor setting (checked before a batch touches its directory)."""
    if executor not in EXECUTORS:
        raise InputError(f"unknown executor {executor!r}; expected one of {', '.join(EXECUTORS)}")
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if address and executor != "ray":
        raise InputError("--address needs --executor ray")


_prestarted: LocalPool | None = None


def _worker_count(workers: int | None, tasks: int | None) -> int:
    """Local workers for ``tasks`` (unknown: None) with ``workers`` asked for (None: every core)."""
    n = workers or os.cpu_count() or 1
    return n if tasks is None else min(n, max(tasks, 1))


def prestart(workers: int | None, tasks: int | None = None, warm: bool = False) -> None:
    """Spawn the local workers of this process's next :func:`make_pool` now, before the caller's
    own imports, so that both import torch and numba side by side: ``reproduce box-pushing``'s
    first cell started 3.9 s after launch with the pool made after the driver's imports (3.7 s).
    ``tasks`` bounds the worker count when known. The next ``make_pool`` with the same worker
    count and ``warm`` adopts them; :func:`discard_prestarted` stops them if none does."""
    global _prestarted
    n = _worker_count(workers, tasks)
    if n > 1 and _prestarted is None:
        _prestarted = LocalPool(_ready, n, warm)
        _prestarted.spawn()


def discard_prestarted() -> None:
    """Stop prestarted workers that no pool adopted (an error before the work, a command that
    turned out to need one worker)."""
    global _prestarted
    if _prestarted is not None:
        _prestarted.stop()
        _prestarted = None


def make_pool(
    fn: Task, executor: str, workers: int | None, address: str | None, tasks: int, warm: bool = False
) -> Pool:
    """The pool named ``executor`` for ``tasks`` calls of ``fn`` (inline when one worker suffices).

    ``warm``: local workers share out the learner's numba compile before their first task
    (:func:`_worker_init`); for tasks that train or solve. Workers started by :func:`prestart`
    with the same count and ``warm`` are adopted.
    """
    global _prestarted
    check_executor(executor, workers, address)
    if executor == "ray":
        return RayPool(fn, workers, address)
    n = _worker_count(workers, tasks)
    early = _prestarted
    if early is not None and (early.slots, early._warm) == (n, warm) and not early._pool._broken:
        _prestarted = None  # adopted (a worker that died before, e.g. killed, broke it: not adopted)
        early.fn = fn
        return early
    discard_prestarted()
    return InlinePool(fn) if n <= 1 else LocalPool(fn, n, warm)


def run_tasks(pool: Pool, tasks: Sequence[tuple[Any, Any]], poll: float = 1.0) -> Iterator[Done | None]:
    """Run every ``(tag, arg)`` of ``tasks`` in order of submission, at most ``pool.slots`` at once.

    Yields each :class:`Done` as it finishes, and None after every ``poll`` seconds that finished
    nothing (for a progress display). On any exception, the caller (a ``try`` around the loop)
    should :meth:`stop` the pool.
    """
    pending = list(tasks)
    while pending or pool.running:
        while pending and pool.running < pool.slots:
            pool.submit(*pending.pop(0))
        finished = pool.next_done(poll)
        yield from finished
        if not finished:
            yield None
