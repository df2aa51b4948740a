"""Batch sweeps: ``av-clpf batch SWEEP.toml --out DIR``.

A sweep file (:mod:`av_clpf.experiments.batch.sweep`) names domains, scenarios, agents, human parameters
and seeds; their product is a set of cells (:mod:`av_clpf.experiments.batch.cells`), each trained and
evaluated once and written atomically to ``DIR/cells/<id>.json``. :func:`run_batch`
(:mod:`av_clpf.experiments.batch.runner`) computes the missing cells on local processes or Ray
(:mod:`av_clpf.experiments.batch.executors`), so an interrupted batch resumes where it stopped.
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
