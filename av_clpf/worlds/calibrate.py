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

import itertools
import tempfile
import time
from collections.abc import Iterator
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


@dataclass(frozen=True)
class CalibrateConfig:
    """How much and how the exploring ego drives."""

    periods: int = 20_000
    """Decision periods to drive (the episode under way is finished) [periods]."""
    nominal_share: float = 0.5
    """Probability that the exploring policy takes the nominal action in a state (else a random
    valid one) [probability]."""

    def __post_init__(self) -> None:
        if self.periods < 1 or not 0.0 <= self.nominal_share <= 1.0:
            raise ValueError("periods must be >= 1 and nominal_share in [0, 1]")


def exploring_policy(
    env: Environment, nominal: np.ndarray, share: float, rng: np.random.Generator
) -> np.ndarray:
    """A deterministic policy [S]: the nominal action w.p. ``share`` per state, else a uniformly
    random valid action."""
    mask = env.mdp.action_mask
    random = np.where(mask, rng.random(mask.shape), -1.0).argmax(axis=1)
    return np.where(rng.random(len(nominal)) < share, nominal, random)


def _loops(env: Environment, world: str, seed: int) -> Iterator:
    """Decision loops of a world, one after another: one highway-env loop; a SUMO simulation per
    ``SumoLoopConfig.episodes_per_simulation`` episodes (yielded with that many), as ``fidelity``
    runs them."""
    if world == "highway-env":
        from av_clpf.worlds.replay import highway_loop

        yield highway_loop(env), None
        return
    from av_clpf.worlds.driving import DecisionLoop
    from av_clpf.worlds.grounding import Grounding
    from av_clpf.worlds.sumo_loop import SumoLoopConfig, SumoWorld, _seed

    cfg = SumoLoopConfig()
    g = Grounding(env)
    for block in itertools.count():
        with tempfile.TemporaryDirectory(prefix="av-clpf-calibrate-") as folder:
            sim = SumoWorld(env, g, cfg, _seed(seed, 29, block), Path(folder))
            sim.start()
            try:
                yield DecisionLoop(sim, g), cfg.episodes_per_simulation
            finally:
                sim.close()


def drive_exploring(
    env: Environment, world: str, config: CalibrateConfig, seed: int, progress: bool | None = None
) -> tuple[np.ndarray, int]:
    """(rows [n, 4] of (state read, commanded speed level, first period of an episode, state read
    after), episodes driven): exploring episodes until ``config.periods`` periods are driven."""
    layout, av = env.meta.layout, env.meta.config
    rng = np.random.default_rng([int(seed), 23])
    nominal = solve(env.mdp).policy
    rows: list[tuple[int, int, bool, int]] = []
    episodes = 0
    with Progress(config.periods, f"calibrate {env.name} in {world}", show=progress) as bar:
        for loop, per_loop in _loops(env, world, seed):
            for _ in itertools.count() if per_loop is None else range(per_loop):
                if len(rows) >= config.periods:
                    break
                before = len(rows)
                policy = exploring_policy(env, nominal, config.nominal_share, rng)
                prev = None
                for d in loop.drive(policy, rng, env.max_steps):
                    if prev is not None:
                        rows.append((*prev, d.state))
                    s_live = layout.decode(np.array([d.live]))[4]
                    cmd = int(new_speed(s_live, modulation_of(np.array([d.action])), av)[0])
                    prev = (d.state, cmd, prev is None)
                if prev is not None and not loop.tally.collision:
                    rows.append((*prev, loop.state))
                episodes += 1
                bar.advance(min(len(rows), config.periods) - min(before, config.periods))
            if len(rows) >= config.periods:
                break
    return np.array(rows, np.int64).reshape(-1, 4), episodes


def calibrate(
    env: Environment,
    world: str,
    *,
    seed: int = 0,
    config: CalibrateConfig | None = None,
    estimator: CalibrationConfig | None = None,
    progress: bool | None = None,
) -> Calibration:
    """Drive exploring episodes in ``world`` (``highway-env`` or ``sumo``) on the network of an AV
    environment and return the calibration of its dynamics (module docstring). Same seed, same
    calibration."""
    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}")
    cfg = config or CalibrateConfig()
    t0 = time.perf_counter()
    arr, episodes = drive_exploring(env, world, cfg, seed, progress)
    meta = env.meta
    counts = count_transitions(
        meta.graph, meta.config, meta.layout, arr[:, 0], arr[:, 1], arr[:, 3], arr[:, 2].astype(bool)
    )
    run = {
        "seed": int(seed),
        "episodes": int(episodes),
        "decision_periods": int(len(arr)),
        "seconds": round(time.perf_counter() - t0, 3),
        "explore": asdict(cfg),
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
    from av_clpf.road import load_environment
    from av_clpf.scenarios import scenario_name

    env = load_environment(scenario, calibration=NONE)  # the exploring ego needs no calibration
    cal = calibrate(env, world, seed=seed, config=config, progress=progress)
    if out is None:
        label = scenario_name(Path(env.meta.network_file))
        out = cache_dir() / calibration_name(cal.network_sha256, world, label)
    cal.save(out, env.meta.graph)
    return out, cal


__all__ = ["CalibrateConfig", "calibrate", "calibrate_network", "drive_exploring", "exploring_policy"]
