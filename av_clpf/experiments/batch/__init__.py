"""Batch sweeps: ``av-clpf batch SWEEP --out DIR``.

A sweep file (:mod:`av_clpf.experiments.batch.sweep`) names domains, scenarios, agents, human parameters
and seeds; their product is a set of cells (:mod:`av_clpf.experiments.batch.cells`), each trained and
evaluated once and written atomically to ``DIR/cells/<id>.json``. :func:`run_batch`
(:mod:`av_clpf.experiments.batch.runner`) computes the missing cells on local processes or Ray
(:mod:`av_clpf.experiments.pool`), so an interrupted batch resumes where it stopped. One batch
at a time per directory: a second is refused with one line naming the holder
(:func:`av_clpf.files.hold_directory`).

May import the core, the domain registry, :mod:`~av_clpf.experiments.study`,
:mod:`~av_clpf.experiments.runs`, :mod:`~av_clpf.experiments.pool` and the leaf modules; not
:mod:`~av_clpf.experiments.reporting` (which reads what a batch wrote).
"""

from __future__ import annotations

from av_clpf.experiments.batch.cells import CellKey, cell_id, compute_cell, load_cells
from av_clpf.experiments.batch.runner import BatchResult, run_batch
from av_clpf.experiments.batch.sweep import HumanGrid, ScenarioGroup, Sweep, load_sweep, parse_sweep

__all__ = [
    "BatchResult",
    "CellKey",
    "HumanGrid",
    "ScenarioGroup",
    "Sweep",
    "cell_id",
    "compute_cell",
    "load_cells",
    "load_sweep",
    "parse_sweep",
    "run_batch",
]
