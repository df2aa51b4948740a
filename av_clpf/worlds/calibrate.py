"""Calibrating the AV MDP's dynamics in a driving world (``av-clpf calibrate``).

An exploring ego drives the network's own traffic -- the traffic that ``fidelity`` and
``sumo-eval`` drive in -- through the one decision loop of :mod:`av_clpf.worlds.driving`. Each
episode follows a fresh exploring policy: in every state the nominal (fastest, goal-reaching)
action with probability :attr:`CalibrateConfig.nominal_share`, else a uniformly random valid one,
so routes and speeds vary and the car both stands at stop lines and arrives fast. Every decision
period is grounded to the discrete state, as ``fidelity`` does, and the periods' transitions of
o, pr and x are counted (:func:`~av_clpf.road.calibration.count_transitions`); the counts become
a :class:`~av_clpf.road.calibration.Calibration` whose rates the MDP then uses.
"""

from __future__ import annotations

import tempfile
from dataclasses import asdict, dataclass

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.core.solvers import solve
from av_clpf.road.actions import modulation_of
from av_clpf.road.calibration import (
    Calibration,
    CalibrationConfig,
    count_transitions,
    discretization,
    network_digest,
)
from av_clpf.road.domain import NONE
from av_clpf.road.mdp import new_speed
from av_clpf.streams import Stream, stream


@dataclass(frozen=True)
class CalibrateConfig:
    """How much and how the exploring ego drives."""

    periods: int = 10_000
    """Decision periods to drive (the episode under way is finished) [periods]."""
    nominal_share: float = 0.5
    """Probability that the exploring policy takes the nominal action in a state (else a random
    valid one) [probability]."""

    highway_block: int = 10
    """highway-env episodes per task [episodes]."""
    sumo_block: int = 5
    """SUMO episodes per task, each task one simulation of its own (its own traffic and warm-up).
    Half of ``SumoLoopConfig.episodes_per_simulation`` so that the exploring drive of a network
    whose episodes are long splits into enough simulations for both workers: test3 (20 episodes
    for 10,000 periods) took 75.7 s wall on 2 idle cores in 2 simulations of 10 episodes, 54.3 s
    in 5 simulations of 5 (25 episodes) [episodes]."""
    workers: int | None = None
    """Worker processes (default: every core); the result does not depend on it [processes]."""

    def __post_init__(self) -> None:
        if (
            self.periods < 1
            or not 0.0 <= self.nominal_share <= 1.0
            or min(self.highway_block, self.sumo_block) < 1
        ):
            raise ValueError("periods, highway_block and sumo_block must be >= 1 and nominal_share in [0, 1]")
        if self.workers is not None and self.workers < 1:
            raise ValueError("workers must be >= 1")


def exploring_policy(
    env: Environment, nominal: np.ndarray, share: float, rng: np.random.Generator
) -> np.ndarray:
    """A deterministic policy [S]: the nominal action w.p. ``share`` per state, else a uniformly
    random valid action."""
    mask = env.mdp.action_mask
    random = np.where(mask, rng.random(mask.shape), -1.0).argmax(axis=1)
    return np.where(rng.random(len(nominal)) < share, nominal, random)


@dataclass(frozen=True)
class ExploreBlock:
    """One piece of a calibration, run in a worker by :func:`explore_block`: the episodes of one
    SUMO simulation, or a block of highway-env episodes."""

    world: str
    scenario: str
    """The scenario the worker loads (uncalibrated: the exploring ego needs no calibration)."""
    seed: int
    index: int
    """Which block: its streams derive from it."""
    episodes: int
    nominal_share: float
    first: int = 0
    """The block's first episode this task drives: highway-env's episodes are independent of
    one another (each has its own stream and a fresh road), so a block may be driven in pieces
    (SUMO's share one simulation: always 0)."""


_ENVIRONMENTS: dict[str, tuple[Environment, np.ndarray]] = {}
"""(uncalibrated environment, nominal policy) by scenario, loaded once per process."""


def _explored(scenario: str) -> tuple[Environment, np.ndarray]:
    if scenario not in _ENVIRONMENTS:
        from av_clpf.road import load_environment

        env = load_environment(scenario, calibration=NONE)
        _ENVIRONMENTS[scenario] = env, solve(env.mdp).policy
    return _ENVIRONMENTS[scenario]


def _loop(env: Environment, block: ExploreBlock, folder: str, restarts: int = 0):
    """The decision loop of the block's world (SUMO: a fresh simulation, started; after
    ``restarts`` gridlocks one with its own seed)."""
    if block.world == "highway-env":
        from av_clpf.worlds.replay import highway_loop

        return highway_loop(env), None
    from av_clpf.worlds.driving import DecisionLoop
    from av_clpf.worlds.grounding import Grounding
    from av_clpf.worlds.sumo_loop import SumoLoopConfig, fresh_simulation

    g = Grounding(env)
    sim = fresh_simulation(
        env, g, SumoLoopConfig(), block.seed, Stream.CALIBRATION_SIMULATION, block.index, restarts, folder
    )
    return DecisionLoop(sim, g), sim


def explore_block(block: ExploreBlock) -> tuple[np.ndarray, int]:
    """(rows [n, 4] of (state read, commanded speed level, first period of an episode, state read
    after), episodes driven) of one block of exploring episodes (module docstring). A SUMO
    episode cut short by a gridlock of the background traffic (:class:`~av_clpf.worlds.sumo_loop.Gridlock`)
    is re-run from its start in a fresh simulation, its rows so far dropped."""
    from av_clpf.worlds.sumo_loop import Gridlock, report_gridlock

    env, nominal = _explored(block.scenario)
    layout, av = env.meta.layout, env.meta.config
    rows: list[tuple[int, int, bool, int]] = []
    with tempfile.TemporaryDirectory(prefix="av-clpf-calibrate-") as folder:
        loop, sim = _loop(env, block, folder)
        restarts, j = 0, block.first
        try:
            while j < block.first + block.episodes:
                rng = stream(block.seed, Stream.CALIBRATION_EPISODE, block.index, j)
                policy = exploring_policy(env, nominal, block.nominal_share, rng)
                prev, kept = None, len(rows)
                try:
                    for d in loop.drive(policy, rng, env.max_steps):
                        if prev is not None:
                            rows.append((*prev, d.state))
                        s_live = layout.decode(np.array([d.live]))[4]
                        cmd = int(new_speed(s_live, modulation_of(np.array([d.action])), av)[0])
                        prev = (d.state, cmd, prev is None)
                except Gridlock as jam:
                    del rows[kept:]
                    sim.close()
                    sim, restarts = None, restarts + 1
                    report_gridlock(f"SUMO calibration simulation {block.index}", restarts, jam, j)
                    loop, sim = _loop(env, block, folder, restarts)
                    continue
                if prev is not None and not loop.tally.collision:
                    rows.append((*prev, loop.state))
                j += 1
        finally:
            if sim is not None:
                sim.close()
    return np.array(rows, np.int64).reshape(-1, 4), block.episodes


def calibration_of(
    scenario: str,
    world: str,
    rows: np.ndarray,
    episodes: int,
    *,
    seed: int,
    config: CalibrateConfig,
    seconds: float,
    estimator: CalibrationConfig | None = None,
) -> Calibration:
    """The :class:`~av_clpf.road.calibration.Calibration` of a scenario's network from the rows of
    its exploring blocks (:func:`explore_block`, in block order)."""
    meta = _explored(scenario)[0].meta
    counts = count_transitions(
        meta.graph, meta.config, meta.layout, rows[:, 0], rows[:, 1], rows[:, 3], rows[:, 2].astype(bool)
    )
    run = {
        "seed": int(seed),
        "episodes": int(episodes),
        "decision_periods": int(len(rows)),
        "seconds": round(seconds, 3),
        "explore": {k: v for k, v in asdict(config).items() if k != "workers"},
    }
    return Calibration(
        world=world,
        network_sha256=network_digest(meta.network_file),
        approaches=meta.graph.approach_edges,
        counts=counts,
        discretization=discretization(meta.config),
        config=estimator or CalibrationConfig(),
        run=run,
    )


def explored_environment(scenario: str) -> Environment:
    """The uncalibrated environment the exploring ego drives (loaded once per process)."""
    return _explored(scenario)[0]


__all__ = [
    "CalibrateConfig",
    "ExploreBlock",
    "calibration_of",
    "explore_block",
    "explored_environment",
    "exploring_policy",
]
