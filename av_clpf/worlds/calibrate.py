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
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.core.solvers import solve
from av_clpf.progress import Progress
from av_clpf.road.actions import modulation_of
from av_clpf.road.calibration import (
    WORLDS,
    Calibration,
    CalibrationConfig,
    cache_dir,
    calibration_name,
    count_transitions,
    discretization,
    network_digest,
)
from av_clpf.road.domain import NONE
from av_clpf.road.mdp import new_speed
from av_clpf.streams import Stream, derived_seed, stream


@dataclass(frozen=True)
class CalibrateConfig:
    """How much and how the exploring ego drives."""

    periods: int = 10_000
    """Decision periods to drive (the episode under way is finished) [periods]."""
    nominal_share: float = 0.5
    """Probability that the exploring policy takes the nominal action in a state (else a random
    valid one) [probability]."""

    highway_block: int = 10
    """highway-env episodes per task (a SUMO task is one simulation's episodes) [episodes]."""
    workers: int | None = None
    """Worker processes (default: every core); the result does not depend on it [processes]."""

    def __post_init__(self) -> None:
        if self.periods < 1 or not 0.0 <= self.nominal_share <= 1.0 or self.highway_block < 1:
            raise ValueError("periods and highway_block must be >= 1 and nominal_share in [0, 1]")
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


_ENVIRONMENTS: dict[str, tuple[Environment, np.ndarray]] = {}
"""(uncalibrated environment, nominal policy) by scenario, loaded once per process."""


def _explored(scenario: str) -> tuple[Environment, np.ndarray]:
    if scenario not in _ENVIRONMENTS:
        from av_clpf.road import load_environment

        env = load_environment(scenario, calibration=NONE)
        _ENVIRONMENTS[scenario] = env, solve(env.mdp).policy
    return _ENVIRONMENTS[scenario]


def _loop(env: Environment, block: ExploreBlock, folder: str):
    """The decision loop of the block's world (SUMO: a fresh simulation, started)."""
    if block.world == "highway-env":
        from av_clpf.worlds.replay import highway_loop

        return highway_loop(env), None
    from av_clpf.worlds.driving import DecisionLoop
    from av_clpf.worlds.grounding import Grounding
    from av_clpf.worlds.sumo_loop import SumoLoopConfig, SumoWorld

    g = Grounding(env)
    sim = SumoWorld(
        env,
        g,
        SumoLoopConfig(),
        derived_seed(block.seed, Stream.CALIBRATION_SIMULATION, block.index),
        Path(folder),
    )
    sim.start()
    return DecisionLoop(sim, g), sim


def explore_block(block: ExploreBlock) -> tuple[np.ndarray, int]:
    """(rows [n, 4] of (state read, commanded speed level, first period of an episode, state read
    after), episodes driven) of one block of exploring episodes (module docstring)."""
    env, nominal = _explored(block.scenario)
    layout, av = env.meta.layout, env.meta.config
    rows: list[tuple[int, int, bool, int]] = []
    with tempfile.TemporaryDirectory(prefix="av-clpf-calibrate-") as folder:
        loop, sim = _loop(env, block, folder)
        try:
            for j in range(block.episodes):
                rng = stream(block.seed, Stream.CALIBRATION_EPISODE, block.index, j)
                policy = exploring_policy(env, nominal, block.nominal_share, rng)
                prev = None
                for d in loop.drive(policy, rng, env.max_steps):
                    if prev is not None:
                        rows.append((*prev, d.state))
                    s_live = layout.decode(np.array([d.live]))[4]
                    cmd = int(new_speed(s_live, modulation_of(np.array([d.action])), av)[0])
                    prev = (d.state, cmd, prev is None)
                if prev is not None and not loop.tally.collision:
                    rows.append((*prev, loop.state))
        finally:
            if sim is not None:
                sim.close()
    return np.array(rows, np.int64).reshape(-1, 4), block.episodes


def drive_exploring(
    scenario: str,
    world: str,
    config: CalibrateConfig,
    seed: int,
    progress: bool | None = None,
    label: str = "",
) -> tuple[np.ndarray, int]:
    """(rows as :func:`explore_block`, episodes driven): blocks of exploring episodes, run on
    ``config.workers`` processes, until the blocks 0..k together hold ``config.periods`` periods.
    The blocks used are that prefix whatever finished first, so the result does not depend on
    the number of workers."""
    from av_clpf.experiments.pool import make_pool
    from av_clpf.worlds.sumo_loop import SumoLoopConfig

    per_block = SumoLoopConfig().episodes_per_simulation if world == "sumo" else config.highway_block
    pool = make_pool(explore_block, "local", config.workers, None, 1 << 30)
    done: dict[int, tuple[np.ndarray, int]] = {}
    submitted = shown = 0

    def prefix() -> tuple[int, int]:
        """(blocks in the finished prefix that reach the target, or 0; its periods)."""
        total = 0
        for i in range(len(done)):
            if i not in done:
                break
            total += len(done[i][0])
            if total >= config.periods:
                return i + 1, total
        return 0, total

    try:
        with Progress(config.periods, f"calibrate {label} in {world}", show=progress) as bar:
            while True:
                used, periods = prefix()
                if used:
                    break
                mean = sum(len(r) for r, _ in done.values()) / max(len(done), 1) or 1.0
                expected = sum(len(r) for r, _ in done.values()) + mean * pool.running
                while pool.running < pool.slots and (not done or expected < config.periods):
                    share = config.nominal_share
                    task = ExploreBlock(world, scenario, int(seed), submitted, per_block, share)
                    pool.submit(submitted, task)
                    submitted += 1
                    expected += mean
                for d in pool.next_done(1.0):
                    if d.error is not None:
                        raise d.error
                    done[d.tag] = d.value
                now = min(prefix()[1], config.periods)
                bar.advance(now - shown)
                shown = now
    except BaseException:
        pool.stop()
        raise
    pool.stop()
    blocks = [done[i] for i in range(used)]
    return np.concatenate([r for r, _ in blocks]), sum(n for _, n in blocks)


def calibrate(
    scenario: str,
    world: str,
    *,
    seed: int = 0,
    config: CalibrateConfig | None = None,
    estimator: CalibrationConfig | None = None,
    progress: bool | None = None,
) -> Calibration:
    """Drive exploring episodes in ``world`` (``highway-env`` or ``sumo``) on the network of an AV
    scenario (a bundled name, a scenario TOML or a network file) and return the calibration of
    its dynamics (module docstring). Same seed, same calibration, on any number of workers."""
    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}")
    cfg = config or CalibrateConfig()
    if Path(scenario).exists():
        scenario = str(Path(scenario).resolve())  # the workers may run elsewhere
    t0 = time.perf_counter()
    env = _explored(scenario)[0]
    arr, episodes = drive_exploring(scenario, world, cfg, seed, progress, env.name)
    meta = env.meta
    counts = count_transitions(
        meta.graph, meta.config, meta.layout, arr[:, 0], arr[:, 1], arr[:, 3], arr[:, 2].astype(bool)
    )
    run = {
        "seed": int(seed),
        "episodes": int(episodes),
        "decision_periods": int(len(arr)),
        "seconds": round(time.perf_counter() - t0, 3),
        "explore": {k: v for k, v in asdict(cfg).items() if k != "workers"},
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


def calibrate_network(
    scenario: str,
    world: str,
    *,
    seed: int = 0,
    config: CalibrateConfig | None = None,
    out: Path | None = None,
    progress: bool | None = None,
) -> tuple[Path, Calibration]:
    """Calibrate a scenario's network (a bundled name, a scenario TOML or a network file) and write
    the file to ``out``, or to the user's cache (:func:`~av_clpf.road.calibration.cache_dir`)
    where every command finds it by the network's content; returns (file, calibration)."""
    from av_clpf.scenarios import scenario_name

    cal = calibrate(scenario, world, seed=seed, config=config, progress=progress)
    env = _explored(str(Path(scenario).resolve()) if Path(scenario).exists() else scenario)[0]
    if out is None:
        label = scenario_name(Path(env.meta.network_file))
        out = cache_dir() / calibration_name(cal.network_sha256, world, label)
    cal.save(out, env.meta.graph)
    return out, cal


__all__ = [
    "CalibrateConfig",
    "ExploreBlock",
    "calibrate",
    "calibrate_network",
    "drive_exploring",
    "explore_block",
    "exploring_policy",
]
