"""Seconds per phase of a continuous world's episodes (``av-clpf fidelity --profile``).

The worlds add the wall time of each phase of their work to :data:`WATCH` (``WATCH.add(phase,
since)``); it counts only while :func:`profiling` is active, so an unprofiled run pays one
``perf_counter`` per timed phase and nothing else (the per-vehicle phases check ``WATCH.on``
first). Phases do not nest: each second is counted once, and what no phase claims is the
caller's ``other``.

Phases (:data:`PHASES`):

* both worlds: ``startup`` (building the world: imports, the lifted network, the grounding; in
  SUMO also ``libsumo.start`` of each simulation, its signal plans and vehicle types),
  ``observe`` (the discrete state read off the world, the goal check of every substep),
  ``setup`` (drawing a trip, placing and removing the ego), ``routing`` (the ego's route);
* highway-env: ``ego`` (the ego's speed layer: gap keeping, junction rules, steering; its rule
  check usually builds the substep's junction-occupancy table, which traffic reuses),
  ``traffic_driving`` (car following and steering of the background vehicles), ``traffic_yielding``
  (their right-of-way checks), ``traffic_spawning`` (spawning and removing them), ``motion``
  (the kinematics of every vehicle and its lane tracking), ``collisions``;
* SUMO: ``traffic_generation`` (randomTrips and duarouter), ``traffic_loading`` (routes into the
  running simulation), ``warmup`` (the warm-up steps), ``stepping`` (``simulation.step`` during
  episodes, and while an ego waits to be inserted), ``substep_reads`` (collisions, the ego's
  presence and speed, the emergency-brake subscription), ``jam_watch`` (the looks for a gridlock,
  :attr:`~av_clpf.worlds.sumo_loop.SumoLoopConfig.jam_share`).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

PHASES = (
    "startup",
    "setup",
    "observe",
    "routing",
    "ego",
    "traffic_driving",
    "traffic_yielding",
    "traffic_spawning",
    "motion",
    "collisions",
    "traffic_generation",
    "traffic_loading",
    "warmup",
    "stepping",
    "substep_reads",
    "jam_watch",
)
"""Every phase a world reports, in the order a profile prints them."""


class Stopwatch:
    """Wall seconds per phase, accumulated while :attr:`on`."""

    def __init__(self) -> None:
        self.on = False
        self.seconds: dict[str, float] = {}

    def add(self, phase: str, since: float) -> float:
        """Count the time from ``since`` (a ``perf_counter`` reading) to now under ``phase``;
        returns now, the start of the next phase."""
        now = time.perf_counter()
        if self.on:
            self.seconds[phase] = self.seconds.get(phase, 0.0) + (now - since)
        return now


WATCH = Stopwatch()
"""The process's stopwatch (each worker process has its own)."""


@contextmanager
def profiling() -> Iterator[dict[str, float]]:
    """Count phases while the block runs; yields the dict of seconds per phase, complete when the
    block ends (phases of an enclosing block are left as they were)."""
    saved_on, saved = WATCH.on, WATCH.seconds
    WATCH.on, WATCH.seconds = True, {}
    out = WATCH.seconds
    try:
        yield out
    finally:
        WATCH.on, WATCH.seconds = saved_on, saved


__all__ = ["PHASES", "WATCH", "Stopwatch", "profiling"]
