"""Which calibration each network of a study uses, fixed before training (``av-clpf run``).

A network's calibration is found by its content (:func:`~av_clpf.road.calibration.find_calibration`:
bundled, then the user's cache). ``run`` makes the choice explicit and durable: a network a user
brings without a calibration is calibrated once (:func:`~av_clpf.worlds.calibrate.calibrate_network`,
with a progress bar) into the cache; and every network given as a file, or with an explicit
``--calibration FILE`` / ``--no-calibration``, gets a scenario TOML in ``OUT/scenarios/`` that
names its network and its calibration, so the runs under ``OUT`` are evaluated, rendered and
driven later with the same dynamics they were trained on; a calibration file is copied beside
its TOML, so ``OUT`` keeps working whatever happens to the cache.
"""

from __future__ import annotations

import os
import sys
import time
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from av_clpf.errors import InputError
from av_clpf.experiments.pool import make_pool
from av_clpf.files import atomic_write, toml_value
from av_clpf.progress import Progress
from av_clpf.road.calibration import WORLDS, find_calibration, network_digest
from av_clpf.road.discretize import AVConfig
from av_clpf.road.domain import AUTO, NONE
from av_clpf.scenarios import looks_like_path, resolve

if TYPE_CHECKING:
    from av_clpf.road.calibration import Calibration, CalibrationConfig
    from av_clpf.worlds.calibrate import CalibrateConfig

SCENARIO_DIR = "scenarios"
"""Folder of ``OUT`` holding the pinned scenario TOMLs."""


def write_scenario(path: Path, data: dict) -> None:
    """A scenario TOML (top-level keys, then a ``[config]`` table), atomically."""
    lines = [f"{k} = {toml_value(v)}" for k, v in data.items() if k != "config"]
    if data.get("config"):
        lines += ["", "[config]", *(f"{k} = {toml_value(v)}" for k, v in data["config"].items())]
    atomic_write(path, "\n".join(lines) + "\n")


def _absolute(scenario: str) -> str:
    """A scenario file as an absolute path (the workers may run elsewhere); a bundled name as is."""
    return str(Path(scenario).resolve()) if Path(scenario).exists() else scenario


def _scenario_data(path: Path) -> dict:
    """The TOML's keys with ``network`` (and a file ``calibration``) as absolute paths; a bare
    network file as ``{"network": ...}``."""
    if not path.name.endswith(".toml"):
        return {"network": os.fspath(path.resolve())}
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    data["network"] = os.fspath((path.parent / data["network"]).resolve())
    if data.get("calibration", AUTO) not in (AUTO, NONE):
        data["calibration"] = os.fspath((path.parent / data["calibration"]).resolve())
    return data


def pin_calibrations(
    networks: list[str],
    keys: list[str],
    out: Path,
    *,
    files: list[str] | None = None,
    none: bool = False,
    world: str | None = None,
    periods: int | None = None,
    seed: int = 0,
) -> list[str]:
    """The scenario each network is to be studied with (module docstring).

    Args:
        networks: Bundled names or (absolute) scenario files, as ``run`` got them.
        keys: Their result keys (:func:`~av_clpf.experiments.study.env_keys`), the pinned files' stems.
        out: The study's output directory.
        files: ``--calibration`` files, each matched to a network by content (InputError if one
            matches none).
        none: ``--no-calibration``: every network uses the uncalibrated dynamics.
        world: The world calibrations come from (default ``AVConfig.calibration_world``).
        periods: Decision periods of a calibration this call runs (default CalibrateConfig's).
        seed: Seed of a calibration this call runs.
    """
    from av_clpf.road import load_environment
    from av_clpf.road.calibration import load_calibration

    world = world or AVConfig().calibration_world
    if world not in WORLDS:
        raise InputError(f"unknown calibration world {world!r} (expected {' or '.join(WORLDS)})")
    paths = [resolve("av", n) for n in networks]
    datas = [_scenario_data(p) for p in paths]
    digests = [network_digest(d["network"]) for d in datas]
    given: dict[int, str] = {}
    for f in files or []:
        named = _file_digest(Path(f))
        matches = [i for i, d in enumerate(digests) if d == named]
        if not matches:
            raise InputError(f"{f}: a calibration of none of the networks given")
        for i in matches:
            env = load_environment(networks[i], calibration=NONE)
            load_calibration(Path(f), env.meta.graph, digests[i], env.meta.config)  # refuse a bad file
            given[i] = os.fspath(Path(f).resolve())
    scenarios = []
    for i, (name, data) in enumerate(zip(networks, datas, strict=True)):
        if i in given:
            choice = given[i]
        elif none:
            choice = NONE
        else:
            choice = data.get("calibration", AUTO)
            if choice == AUTO:
                found = find_calibration(digests[i], world) or calibrate_once(
                    name, keys[i], world, seed, periods
                )
                choice = os.fspath(found)
            if not looks_like_path(name) and world == AVConfig().calibration_world:
                scenarios.append(name)  # bundled: found by content, as every command finds it
                continue
        pinned = out / SCENARIO_DIR / f"{keys[i]}.toml"
        if choice != NONE:  # a copy beside the TOML: OUT keeps working whatever happens to the cache
            copy = pinned.with_suffix(".calibration.json")
            atomic_write(copy, Path(choice).read_bytes())
            choice = copy.name
        write_scenario(pinned, {**data, "calibration": choice})
        scenarios.append(os.fspath(pinned.resolve()))
    return scenarios


def world_environment(scenario: str, world: str, *, seed: int = 0, periods: int | None = None):
    """The AV environment of a scenario with its network's dynamics as calibrated from ``world``
    (found by content, bundled or cached; calibrated once into the cache if missing): the
    tabular model that predicts what that world does (``fidelity``, Table II in the worlds)."""
    from av_clpf.road import load_environment
    from av_clpf.road.domain import calibration_file

    found = calibration_file(scenario, world)
    if found is None:
        name = load_environment(scenario, calibration=NONE).name
        found = calibrate_once(scenario, name, world, seed, periods)
    return load_environment(scenario, calibration=found)


HIGHWAY_PIECE = 2
"""highway-env episodes per task: a block is driven in pieces (its episodes are independent), so
the workers share a block's episodes rather than one worker driving the last block alone; the
blocks and so the result stay the same [episodes]."""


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
    the number of workers. A highway-env block is driven in pieces of :data:`HIGHWAY_PIECE`
    episodes (a SUMO block, one simulation, whole)."""
    from av_clpf.worlds.calibrate import ExploreBlock, explore_block

    per_block = config.sumo_block if world == "sumo" else config.highway_block
    piece = per_block if world == "sumo" else min(HIGHWAY_PIECE, per_block)
    pool = make_pool(explore_block, "local", config.workers, None, 1 << 30)
    done: dict[int, tuple[np.ndarray, int]] = {}  # finished blocks
    pieces: dict[int, dict[int, tuple[np.ndarray, int]]] = {}  # unfinished: block -> first -> piece
    next_block = next_first = 0
    driven: list[int] = []  # periods of each finished piece
    shown = 0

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
                mean = sum(driven) / max(len(driven), 1) or 1.0
                expected = sum(driven) + mean * pool.running
                # a block once begun is submitted whole: only whole blocks count
                while pool.running < pool.slots and (not driven or expected < config.periods or next_first):
                    share = config.nominal_share
                    count = min(piece, per_block - next_first)
                    task = ExploreBlock(world, scenario, int(seed), next_block, count, share, next_first)
                    pool.submit((next_block, next_first), task)
                    next_first += count
                    if next_first >= per_block:
                        next_block, next_first = next_block + 1, 0
                    expected += mean
                for d in pool.next_done(1.0):
                    if d.error is not None:
                        raise d.error
                    block, first = d.tag
                    driven.append(len(d.value[0]))
                    got = pieces.setdefault(block, {})
                    got[first] = d.value
                    if sum(n for _, n in got.values()) == per_block:
                        parts = [got[f] for f in sorted(got)]
                        done[block] = np.concatenate([r for r, _ in parts]), per_block
                        del pieces[block]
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
    from av_clpf.worlds.calibrate import CalibrateConfig, calibration_of, explored_environment

    if world not in WORLDS:
        raise ValueError(f"unknown world {world!r}")
    cfg = config or CalibrateConfig()
    scenario = _absolute(scenario)
    t0 = time.perf_counter()
    env = explored_environment(scenario)
    rows, episodes = drive_exploring(scenario, world, cfg, seed, progress, env.name)
    seconds = time.perf_counter() - t0
    return calibration_of(
        scenario, world, rows, episodes, seed=seed, config=cfg, seconds=seconds, estimator=estimator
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
    from av_clpf.road.calibration import cache_dir, calibration_name
    from av_clpf.scenarios import scenario_name
    from av_clpf.worlds.calibrate import explored_environment

    cal = calibrate(scenario, world, seed=seed, config=config, progress=progress)
    env = explored_environment(_absolute(scenario))
    if out is None:
        label = scenario_name(Path(env.meta.network_file))
        out = cache_dir() / calibration_name(cal.network_sha256, world, label)
    cal.save(out, env.meta.graph)
    return out, cal


def calibrate_once(scenario: str, label: str, world: str, seed: int, periods: int | None) -> Path:
    """Calibrate a network that has no calibration from ``world`` into the user's cache, saying so."""
    from av_clpf.worlds.calibrate import CalibrateConfig

    explore = CalibrateConfig() if periods is None else CalibrateConfig(periods=periods)
    print(
        f"[av-clpf] calibrating {label} in {world} ({explore.periods} decision periods, once: the result "
        "is cached)",
        file=sys.stderr,
        flush=True,
    )
    return calibrate_network(scenario, world, seed=seed, config=explore)[0]


def _file_digest(path: Path) -> str:
    """The network digest a calibration file names ('' if unreadable; load_calibration says why)."""
    import json

    try:
        return str(json.loads(path.read_text(encoding="utf-8")).get("network_sha256", ""))
    except (OSError, ValueError, AttributeError):
        raise InputError(f"{path}: not a readable calibration file") from None


__all__ = [
    "SCENARIO_DIR",
    "calibrate",
    "calibrate_network",
    "calibrate_once",
    "drive_exploring",
    "pin_calibrations",
    "world_environment",
    "write_scenario",
]
