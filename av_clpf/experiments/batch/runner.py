"""``run_batch``: compute every missing cell of a sweep into ``DIR``, resumably.

    DIR/sweep.toml        the sweep file as given (for the reader)
    DIR/sweep.json        {"format", "fingerprint", "sweep": normalized sweep, "cells": [ids]}
    DIR/cells/<id>.json   one finished cell (ok or failed), written atomically
    DIR/runs/<id>/        the cell's run directory (``av_clpf.experiments.runs``), written before its cell

A rerun with the same sweep skips the cells whose file says ``ok`` and retries failed ones; the
same sweep with other seeds keeps the finished cells and lists its own (the report reads the
listed ones); a DIR of a different sweep (another fingerprint, seeds aside) is refused, never mixed.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from av_clpf.errors import InputError
from av_clpf.experiments.batch.cells import (
    CellKey,
    cell_path,
    clean_temporaries,
    compute_cell,
    failed_cell,
    read_cell,
    write_cell,
)
from av_clpf.experiments.batch.sweep import Sweep, family_of
from av_clpf.experiments.pool import Done, check_executor, make_pool, run_tasks
from av_clpf.files import atomic_write, hold_directory, write_json
from av_clpf.progress import Progress

FORMAT = 1
"""Version of ``DIR/sweep.json``."""
POLL = 1.0
"""How often the progress display refreshes while cells run [s]."""


@dataclass(frozen=True)
class BatchResult:
    """What one ``run_batch`` call did."""

    total: int
    """Cells in the sweep."""
    done: int
    """Cells computed by this call that succeeded."""
    skipped: int
    """Cells already finished (status ok) before this call."""
    failed: int
    """Cells computed by this call that failed (recorded with their error)."""
    seconds: float
    """Wall time of this call [s]."""
    out: Path = Path()
    """The batch directory."""
    failed_ids: tuple[str, ...] = field(default=())
    """Ids of the failed cells."""
    retried: int = 0
    """Cells that had failed in an earlier call and were recomputed by this one."""

    @property
    def ok(self) -> bool:
        return self.failed == 0 and self.done + self.skipped == self.total


def _claim(sweep: Sweep, out: Path, ids: list[str], sweep_text: str | None) -> None:
    """Write DIR/sweep.json (or check that DIR holds this sweep). A sweep that differs only in
    its seeds is the same study: the directory takes it, keeps every finished cell (cells are
    per seed) and lists the new seeds' cells, so ``--seeds 5`` after ``--seeds 3`` runs two."""
    meta = out / "sweep.json"
    if meta.is_file():
        try:
            old = json.loads(meta.read_text())
            same = family_of(old["sweep"]) == sweep.family  # equal fingerprints: equal families
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise InputError(f"{meta}: unreadable ({err}); use a new --out") from None
        if not same:
            raise InputError(
                f"{out} holds cells of a different sweep (fingerprint {old['fingerprint'][:12]}, this "
                f"sweep {sweep.fingerprint[:12]}; only the seeds may differ); use a new --out"
            )
    elif (out / "cells").is_dir() and any((out / "cells").glob("*.json")):
        raise InputError(f"{out} holds cells but no sweep.json; use a new --out")
    write_json(
        meta, {"format": FORMAT, "fingerprint": sweep.fingerprint, "sweep": sweep.to_dict(), "cells": ids}
    )
    atomic_write(out / "sweep.toml", sweep_text if sweep_text is not None else sweep.to_toml())


class _Progress:
    """The batch's progress: done, running, failed and ETA on the bar, a plain line per cell in logs."""

    def __init__(self, name: str, total: int, skipped: int) -> None:
        self.total = total
        self.finished, self.failed, self.computed = skipped, 0, 0
        self.t0 = time.perf_counter()
        self.display = Progress(total, f"batch {name}", lines=True, initial=skipped)

    def eta(self) -> str:
        if not self.computed:
            return "?"
        left = (time.perf_counter() - self.t0) / self.computed * (self.total - self.finished)
        return f"{left:.0f} s"

    def refresh(self, running: int, draw: bool = True) -> None:
        self.display.postfix(
            f"done {self.finished}/{self.total}, running {running}, failed {self.failed}, ETA {self.eta()}",
            refresh=draw,
        )

    def cell(self, cell: dict, label: str, running: int) -> None:
        self.finished += 1
        self.computed += 1
        self.failed += cell["status"] != "ok"
        what = f"{label} {cell['status']} {cell['seconds']:.1f} s"
        if cell["status"] != "ok":
            what += f": {cell['error']}"
        self.refresh(running, draw=False)
        self.display.advance(
            message=f"{self.finished}/{self.total} done, {running} running, {self.failed} failed, "
            f"ETA {self.eta()} ({what})"
        )
        if cell["status"] != "ok" and self.display.bar is not None:
            self.display.log(what)

    def close(self) -> None:
        self.display.close()


EPOCH_COST = {"av": 4.0, "box-pushing": 1.0}
"""Relative cost of one training epoch per domain [-] (docs/batch.md); the longest cells are
started first so that the last ones to finish are short (the order changes no cell's numbers)."""


def expected_cost(key: CellKey) -> float:
    """A cell's relative cost: training epochs of a learning agent, weighted by domain."""
    from av_clpf.core.agents import agent_prior

    trains = agent_prior(key.agent) is not None
    return EPOCH_COST.get(key.domain, 1.0) * (key.epochs if trains else 0.0)


def run_batch(
    sweep: Sweep,
    out: Path,
    *,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
    sweep_text: str | None = None,
) -> BatchResult:
    """Compute every cell of ``sweep`` that ``out`` does not hold yet.

    Args:
        sweep: the parsed sweep.
        out: the batch directory (created if needed).
        executor: ``local`` (processes on this machine) or ``ray``.
        workers: cells at once (default: all cores; 1 runs inline in this process).
        address: an existing Ray cluster (``--executor ray`` only; default: a local instance).
        sweep_text: the sweep file's text, copied to ``DIR/sweep.toml`` (default: rendered).

    Raises:
        InputError: ``out`` holds another sweep or is in use by another process (named in the
            message), or a bad executor setting.
        KeyboardInterrupt: on Ctrl-C, after stopping the workers; finished cells stay written.
    """
    t0 = time.perf_counter()
    check_executor(executor, workers, address)
    with hold_directory(Path(out)) as out:
        keys = sweep.cells()
        _claim(sweep, out, [k.id for k in keys], sweep_text)
        clean_temporaries(out)
        todo, skipped, retried = _todo(out, keys)
        failed_ids, done = _compute(sweep.name, out, keys, todo, skipped, retried, executor, workers, address)
    return BatchResult(
        total=len(keys),
        done=done,
        skipped=skipped,
        failed=len(failed_ids),
        seconds=time.perf_counter() - t0,
        out=out,
        failed_ids=tuple(failed_ids),
        retried=retried,
    )


def _todo(out: Path, keys: list[CellKey]) -> tuple[list[CellKey], int, int]:
    """The cells still to compute, how many are finished, and how many failed before."""
    todo, skipped, retried = [], 0, 0
    for k in keys:
        path = cell_path(out, k.id)
        status = read_cell(path).get("status") if path.is_file() else None
        if status == "ok":
            skipped += 1
        else:
            retried += status is not None
            todo.append(k)
    return todo, skipped, retried


def _outcome(done: Done) -> dict:
    """A pool's result as a cell outcome; an error outside the cell's own computation (a worker
    that died) becomes a failed cell."""
    if done.error is not None:
        return {"cell": failed_cell(done.tag.to_dict(), done.error), "run": {}}
    return done.value


def _compute(
    name: str,
    out: Path,
    keys: list[CellKey],
    todo: list[CellKey],
    skipped: int,
    retried: int,
    executor: str,
    workers: int | None,
    address: str | None,
) -> tuple[list[str], int]:
    """Compute ``todo`` (longest first), writing each cell as it finishes; (failed ids, ok count)."""
    pool = make_pool(compute_cell, executor, workers, address, len(todo), warm=True) if todo else None
    mode = f"{pool.slots} {pool.name} worker(s)" if pool else "nothing to do"
    print(
        f"[av-clpf] batch {name}: {len(keys)} cells, {skipped} already done, {len(todo)} to run"
        + (f" ({retried} failed before, retrying)" if retried else "")
        + f"; {mode}; {out}",
        file=sys.stderr,
        flush=True,
    )
    progress = _Progress(name, len(keys), skipped)
    labels = {k.id: k.label for k in keys}
    failed_ids: list[str] = []
    ok = finished = 0
    pending = sorted(todo, key=expected_cost, reverse=True)  # stable: sweep order among equals
    try:
        if pool is not None:
            for done in run_tasks(pool, [(k, k.to_dict()) for k in pending], POLL):
                if done is not None:
                    outcome = _outcome(done)
                    cell = outcome["cell"]
                    write_cell(out, outcome)
                    finished += 1
                    if cell["status"] == "ok":
                        ok += 1
                    else:
                        failed_ids.append(cell["id"])
                    progress.cell(
                        cell, labels.get(cell["id"], cell["id"]), min(pool.slots, len(todo) - finished)
                    )
                progress.refresh(pool.running)
    except BaseException:
        if pool is not None:
            pool.stop()
        raise
    finally:
        progress.close()
    if pool is not None:
        pool.close()
    return failed_ids, ok
