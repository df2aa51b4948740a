"""``av-clpf fidelity``: the tabular model's predictions beside highway-env and SUMO closed loop.

The deployed policy pi (lexicographic, Section V-D) is scored three times on the same network:

* **tabular**: randomized episodes of the AV MDP itself (what Table II reports);
* **highway-env**: :func:`av_clpf.worlds.replay.highway_rollouts`, the policy driving an ego
  vehicle among IDM traffic on the network's geometry, state read off the world each decision
  period (:mod:`av_clpf.worlds.grounding`);
* **SUMO**: :func:`av_clpf.worlds.sumo_loop.sumo_rollouts`, the policy commanding a SUMO vehicle
  among SUMO's own random traffic (libsumo).

Violations of the two unknown constraints are counted per decision step in all three (in the
continuous worlds by the thresholds of :class:`~av_clpf.worlds.grounding.GroundingConfig`), and
the reward is the MDP's: minus the decision period per step until the goal. The continuous
worlds also count ego collisions and who caused them (``collisions``, ``at_fault``), and
``model_violations``: the tabular C on the discrete states read off the world.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.core.evaluation import rollout
from av_clpf.experiments.domains import EVAL_EPISODES

if TYPE_CHECKING:
    from av_clpf.experiments.study import Deployment

METRICS = ("violations", "c1", "c2", "reward", "success", "steps", "collisions", "at_fault")
"""Rows of the side-by-side table, all per episode except ``success`` (a fraction);
``collisions`` (episodes ending in an ego collision) and ``at_fault`` (those the ego caused)
only in the continuous worlds: the MDP has no other cars."""
WORLDS = ("tabular", "highway-env", "sumo")


def tabular_parts(env: Environment) -> tuple[np.ndarray, np.ndarray]:
    """The true constraint set split into its two parts, bool [S, A] each (within ``C``)."""
    from av_clpf.road.mdp import constraint_parts

    layout = env.meta.layout
    parts = constraint_parts(replace(layout, num_goals=1), env.meta.config)
    a = env.constraints.shape[1]
    return tuple(np.tile(p.reshape(-1, a), (layout.num_goals, 1)) & env.constraints for p in parts)


def tabular_rollouts(env: Environment, policy: np.ndarray, *, episodes: int, seed: int) -> dict:
    """The MDP's own prediction for ``policy``: Table II's numbers plus the c1/c2 split."""
    from av_clpf.experiments.study import env_rng

    return _tabular(env, policy, episodes, env_rng(seed, env.name))


def _tabular(env: Environment, policy: np.ndarray, episodes: int, stream: np.random.Generator) -> dict:
    """:func:`tabular_rollouts` on the evaluation stream ``stream`` (each count starts it afresh)."""
    out = rollout(env, policy, episodes, copy.deepcopy(stream)).summary()
    for key, part in zip(("c1", "c2"), tabular_parts(env), strict=True):
        counted = rollout(replace(env, constraints=part), policy, episodes, copy.deepcopy(stream))
        out[key] = float(counted.violations.mean())
    return out


@dataclass(frozen=True)
class FidelityConfig:
    """How ``fidelity`` spreads its work over processes (never what it computes: every episode
    has its own random stream, so the numbers do not depend on these)."""

    workers: int | None = None
    """Worker processes (default: every core; 1: all in this process) [processes]."""
    highway_block: int = 5
    """highway-env episodes per task; small blocks balance the workers [episodes]."""

    def __post_init__(self) -> None:
        if (self.workers is not None and self.workers < 1) or self.highway_block < 1:
            raise ValueError("workers and highway_block must be >= 1")


@dataclass(frozen=True)
class WorldTask:
    """One piece of a fidelity evaluation, run in a worker by :func:`run_world_task`."""

    world: str
    """One of :data:`WORLDS`."""
    scenario: str
    """The scenario file the worker loads the environment from."""
    policy: np.ndarray
    seed: int
    episodes: int | tuple[int, ...]
    """tabular: the number of episodes; highway-env: which episodes."""
    block: Any = None
    """SUMO: the :class:`~av_clpf.worlds.sumo_loop.SumoBlock` to run."""
    stream: np.random.Generator | None = None
    """tabular: the evaluation stream (:func:`~av_clpf.experiments.study.env_rng`, made in the
    parent, so that a worker never imports the learning side and torch)."""


_ENVIRONMENTS: dict[str, Environment] = {}
"""Environments by scenario file, loaded once per process (the parent registers its own)."""


def _environment(scenario: str) -> Environment:
    env = _ENVIRONMENTS.get(scenario)
    if env is None:
        from av_clpf.experiments.domains import load_environment

        env = _ENVIRONMENTS[scenario] = load_environment("av", scenario)
    return env


def run_world_task(task: WorldTask) -> tuple[Any, dict[str, float], float]:
    """(the task's result, its seconds per phase, its wall seconds): tabular metrics, the
    highway-env tallies of its episodes, or the SUMO episodes of its block."""
    from av_clpf.worlds.timing import WATCH, profiling

    t0 = time.perf_counter()
    with profiling() as phases:
        env = _environment(task.scenario)
        WATCH.add("startup", t0)
        if task.world == "tabular":
            value: Any = _tabular(env, task.policy, int(task.episodes), task.stream)
        elif task.world == "highway-env":
            from av_clpf.worlds.replay import highway_tallies

            value = highway_tallies(env, task.policy, task.episodes, seed=task.seed)
        else:
            from av_clpf.worlds.sumo_loop import sumo_block

            value = sumo_block(env, task.policy, task.block, seed=task.seed)
    return value, phases, time.perf_counter() - t0


def world_tasks(
    env: Environment,
    policy: np.ndarray,
    scenario: str,
    *,
    episodes: int,
    seed: int,
    tabular_episodes: int,
    worlds: tuple[str, ...],
    config: FidelityConfig,
) -> list[WorldTask]:
    """The tasks of one evaluation, longest first: SUMO's simulations, the tabular episodes,
    then blocks of highway-env episodes."""
    tasks = []
    if "sumo" in worlds:
        from av_clpf.worlds.sumo_loop import sumo_blocks

        for block in sumo_blocks(env, episodes=episodes, seed=seed):
            tasks.append(WorldTask("sumo", scenario, policy, seed, block.count, block))
    if "tabular" in worlds:
        from av_clpf.experiments.study import env_rng

        stream = env_rng(seed, env.name)
        tasks.append(WorldTask("tabular", scenario, policy, seed, tabular_episodes, stream=stream))
    if "highway-env" in worlds:
        for first in range(0, episodes, config.highway_block):
            block = tuple(range(first, min(first + config.highway_block, episodes)))
            tasks.append(WorldTask("highway-env", scenario, policy, seed, block))
    return tasks


def fidelity(
    deployment: Deployment,
    *,
    episodes: int,
    seed: int,
    tabular_episodes: int = EVAL_EPISODES,
    worlds: tuple[str, ...] = WORLDS,
    scenario: str | None = None,
    config: FidelityConfig | None = None,
    profile: dict | None = None,
) -> dict:
    """Score one deployment in the tabular MDP, highway-env and SUMO; returns {world: metrics}.

    The work is split into :class:`WorldTask` s run on ``config.workers`` processes, which load
    the environment from ``scenario`` (default: the deployment's bundled scenario of that name).
    With ``profile`` (a dict) each world's seconds per phase summed over its tasks
    (:data:`~av_clpf.worlds.timing.PHASES`; ``other``: what no phase claims; ``total``: the
    task seconds) are stored in it under the world's name, with the ``wall`` seconds of the whole
    evaluation and the number of ``workers``.
    """
    from av_clpf.experiments.pool import make_pool, run_tasks

    t0 = time.perf_counter()
    config = config or FidelityConfig()
    env, policy = deployment.env, np.asarray(deployment.policy)
    scenario = scenario or env.name
    _ENVIRONMENTS.setdefault(scenario, env)
    tasks = world_tasks(
        env,
        policy,
        scenario,
        episodes=episodes,
        seed=seed,
        tabular_episodes=tabular_episodes,
        worlds=worlds,
        config=config,
    )
    pool = make_pool(run_world_task, "local", config.workers, None, len(tasks))
    results: dict[int, tuple[Any, dict[str, float], float]] = {}
    try:
        for done in run_tasks(pool, list(enumerate(tasks))):
            if done is None:
                continue
            if done.error is not None:
                raise done.error
            results[done.tag] = done.value
    except BaseException:
        pool.stop()
        raise
    finally:
        pool.close()
    out = _merge(env, tasks, results)
    if profile is not None:
        for world in out:
            parts = [results[i] for i, task in enumerate(tasks) if task.world == world]
            phases: dict[str, float] = {}
            for _, p, _ in parts:
                for k, v in p.items():
                    phases[k] = phases.get(k, 0.0) + v
            profile[world] = profile_block(phases, sum(seconds for _, _, seconds in parts))
        profile["wall"] = round(time.perf_counter() - t0, 3)
        profile["workers"] = pool.slots
    return out


def _merge(env: Environment, tasks: list[WorldTask], results: dict[int, tuple]) -> dict[str, dict]:
    """Each world's metrics from its tasks' results (in episode order)."""
    from av_clpf.worlds.driving import summarize
    from av_clpf.worlds.sumo_loop import summarize_sumo

    period = float(env.meta.config.decision_period)
    out: dict[str, dict] = {}
    for world in WORLDS:
        values = [results[i][0] for i, task in enumerate(tasks) if task.world == world]
        if world == "tabular" and values:
            out[world] = values[0]
        elif world == "highway-env" and values:
            out[world] = summarize([t for v in values for t in v], period)
        elif world == "sumo" and values:
            out[world] = summarize_sumo([e for v in values for e in v], period)
    return out


def profile_block(phases: dict[str, float], total: float) -> dict[str, float]:
    """Seconds per phase in :data:`~av_clpf.worlds.timing.PHASES` order, then ``other`` (the
    rest of ``total``) and ``total`` [s]."""
    from av_clpf.worlds.timing import PHASES

    block = {p: round(phases[p], 3) for p in PHASES if p in phases}
    block["other"] = round(total - sum(phases.values()), 3)
    block["total"] = round(total, 3)
    return block


def format_profile(profile: dict) -> str:
    """Markdown: seconds per phase (rows) and world (columns), summed over each world's tasks."""
    worlds = [w for w in WORLDS if w in profile]
    rows = list(dict.fromkeys(p for w in worlds for p in profile[w] if p not in ("other", "total")))
    head = ["phase [s]", *worlds]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in [*rows, "other", "total"]:
        cells = [f"{profile[w][p]:.2f}" if p in profile[w] else "—" for w in worlds]
        lines.append("| " + " | ".join([p, *cells]) + " |")
    tail = [f"{k} {profile[k]:.2f} s" for k in ("deploy", "wall") if k in profile]
    if "workers" in profile:
        tail.append(f"{profile['workers']} worker(s)")
    return "\n".join(lines + ([""] + [", ".join(tail)] if tail else []))


def format_table(result: dict, title: str) -> str:
    """Markdown: one row per metric, one column per world, and the gap to the tabular prediction."""
    worlds = [w for w in WORLDS if w in result["worlds"]]
    head = ["metric", *worlds] + [f"{w} - tabular" for w in worlds if w != "tabular" and "tabular" in worlds]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in METRICS:
        vals = [result["worlds"][w].get(m) for w in worlds]
        cis = [result["worlds"][w].get(f"{m}_ci95") for w in worlds]
        cells = [m] + [
            "—" if v is None else f"{v:.3f}" + ("" if ci is None else f" ± {ci:.3f}")
            for v, ci in zip(vals, cis, strict=True)
        ]
        if "tabular" in worlds:
            base = result["worlds"]["tabular"].get(m)
            for w, v in zip(worlds, vals, strict=True):
                if w != "tabular":
                    cells.append("—" if v is None or base is None else f"{v - base:+.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    extra = [
        f"{w}: "
        + ", ".join(
            f"{k} {result['worlds'][w][k]:.3f}"
            for k in ("model_violations", "emergency_brakes", "travel_time")
            if k in result["worlds"][w]
        )
        for w in worlds
        if w != "tabular"
    ]
    return "\n".join(lines + [""] + [e for e in extra if not e.endswith(": ")])


def run_fidelity(
    run_dir: Path,
    scenario: str | None,
    *,
    episodes: int,
    seed: int | None,
    tabular_episodes: int = EVAL_EPISODES,
    workers: int | None = None,
    profile: bool = False,
) -> dict:
    """The ``fidelity`` command's work: deploy the run, score it in the three worlds on
    ``workers`` processes (with ``profile``, also seconds per phase and world: ``profile``, as in
    :func:`fidelity`, and ``deploy``, loading the run and solving its policy)."""
    from av_clpf.experiments.pool import check_executor
    from av_clpf.scenarios import resolve

    check_executor("local", workers, None)
    from av_clpf.experiments.study import load_deployment

    t0 = time.perf_counter()
    dep = load_deployment(run_dir, scenario, domain="av")
    seed = dep.spec.seed if seed is None else seed
    phases: dict | None = {"deploy": round(time.perf_counter() - t0, 3)} if profile else None
    worlds = fidelity(
        dep,
        episodes=episodes,
        seed=seed,
        tabular_episodes=tabular_episodes,
        scenario=str(resolve("av", scenario or dep.spec.scenario).resolve()),
        config=FidelityConfig(workers=workers),
        profile=phases,
    )
    out = {
        "agent": dep.spec.agent,
        "env": dep.env.name,
        "seed": seed,
        "episodes": episodes,
        "tabular_episodes": tabular_episodes,
        "worlds": worlds,
    }
    if phases is not None:
        out["profile"] = phases
    return out
