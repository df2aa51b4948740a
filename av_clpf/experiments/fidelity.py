"""``av-clpf fidelity``: the tabular model's predictions beside highway-env and SUMO closed loop.

The deployed policy pi (lexicographic, Section V-D) is scored on the same network:

* **tabular**: randomized episodes of the AV MDP itself (what Table II reports), on the run's
  own model, and for each continuous world W on the model calibrated from W (``models``), with
  the run's C-hat deployed there: the tabular prediction of what W does;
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
    from av_clpf.experiments.deploying import Deployment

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
    from av_clpf.experiments.deploying import env_rng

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
    """One of :data:`WORLDS`, or ``preload`` (:func:`start_pool`)."""
    scenario: str
    """The scenario file the worker loads the environment from."""
    policy: np.ndarray
    seed: int
    episodes: int | tuple[int, ...]
    """tabular: the number of episodes; highway-env: which episodes."""
    block: Any = None
    """SUMO: the :class:`~av_clpf.worlds.sumo_loop.SumoBlock` to run."""
    model: str | None = None
    """The world whose calibration the worker's environment uses (None: the scenario's own)."""
    stream: np.random.Generator | None = None
    """tabular: the evaluation stream (:func:`~av_clpf.experiments.deploying.env_rng`, made in the
    parent, so that a worker never imports the learning side and torch)."""


_ENVIRONMENTS: dict[tuple[str, str | None], Environment] = {}
"""Environments by (scenario file, calibration world), loaded once per process (the parent
registers its own)."""


def _environment(scenario: str, model: str | None = None) -> Environment:
    env = _ENVIRONMENTS.get((scenario, model))
    if env is None:
        if model is None:
            from av_clpf.experiments.domains import load_environment

            env = load_environment("av", scenario)
        else:
            from av_clpf.experiments.calibration import world_environment

            env = world_environment(scenario, model)
        _ENVIRONMENTS[scenario, model] = env
    return env


def run_world_task(task: WorldTask) -> tuple[Any, dict[str, float], float]:
    """(the task's result, its seconds per phase, its wall seconds): tabular metrics, the
    highway-env tallies of its episodes, or the SUMO episodes of its block."""
    from av_clpf.worlds.timing import WATCH, profiling

    t0 = time.perf_counter()
    with profiling() as phases:
        if task.world == "preload":
            _preload(task.scenario)
            WATCH.add("startup", t0)
            return None, phases, time.perf_counter() - t0
        env = _environment(task.scenario, task.model)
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


def _preload(scenario: str) -> None:
    """What every worker's tasks load, loaded now: the environments calibrated from the two
    worlds and the highway-env network (built once per process,
    :func:`~av_clpf.worlds.road_network.network_for_file`); the scenario's own environment is
    left to the one tabular task that uses it."""
    from av_clpf.worlds.replay import highway_loop

    _environment(scenario, "sumo")
    highway_loop(_environment(scenario, "highway-env"))
    import libsumo  # noqa: F401


def task_count(episodes: int, worlds: tuple[str, ...], config: FidelityConfig) -> int:
    """At most how many :class:`WorldTask` s :func:`world_tasks` makes (sizes the pool)."""
    from av_clpf.worlds.sumo_loop import SumoLoopConfig

    count = len(WORLDS)
    if "sumo" in worlds:
        count += -(-episodes // SumoLoopConfig().episodes_per_simulation)
    if "highway-env" in worlds:
        count += -(-episodes // config.highway_block)
    return count


def start_pool(scenario: str, *, episodes: int, worlds: tuple[str, ...] = WORLDS, config: FidelityConfig):
    """The process pool of one evaluation, its workers already loading what their tasks need
    (imports, the environments, the lifted network: :func:`_preload`) while this process loads
    and deploys the run, which otherwise leaves a core idle for as long. The numbers do not
    change: a worker loads the same things, only sooner."""
    from av_clpf.experiments.pool import make_pool

    pool = make_pool(run_world_task, "local", config.workers, None, task_count(episodes, worlds, config))
    if pool.slots > 1:
        for i in range(pool.slots):
            pool.submit(("preload", i), WorldTask("preload", scenario, None, 0, 0))
    return pool


def world_tasks(
    policies: dict[str | None, np.ndarray],
    scenario: str,
    *,
    episodes: int,
    seed: int,
    tabular_episodes: int,
    worlds: tuple[str, ...],
    config: FidelityConfig,
    shared: set[str] = frozenset(),
) -> list[WorldTask]:
    """The tasks of one evaluation, longest first: SUMO's simulations, the tabular episodes,
    then blocks of highway-env episodes. ``policies``: the deployment policy on the run's own
    model (key None) and on each continuous world's calibrated model (key: the world); a world
    is driven with its model's policy, and that model's tabular episodes predict it."""
    from av_clpf.experiments.deploying import env_rng

    tasks = []
    if "sumo" in worlds:
        from av_clpf.worlds.sumo_loop import sumo_blocks

        env = _environment(scenario, "sumo")
        for block in sumo_blocks(env, episodes=episodes, seed=seed):
            tasks.append(WorldTask("sumo", scenario, policies["sumo"], seed, block.count, block, "sumo"))
    for model, policy in policies.items():
        if (model is None and "tabular" not in worlds) or model in shared:
            continue
        stream = env_rng(seed, _environment(scenario, model).name)
        tasks.append(
            WorldTask("tabular", scenario, policy, seed, tabular_episodes, stream=stream, model=model)
        )
    if "highway-env" in worlds:
        for first in range(0, episodes, config.highway_block):
            block = tuple(range(first, min(first + config.highway_block, episodes)))
            tasks.append(
                WorldTask("highway-env", scenario, policies["highway-env"], seed, block, model="highway-env")
            )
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
    pool: Any = None,
) -> dict:
    """Score one deployment in the tabular MDP, highway-env and SUMO.

    Each continuous world W is driven by the deployment on the model calibrated from W
    (:func:`~av_clpf.experiments.calibration.world_environment`; the run's C-hat, deployed there
    by :func:`~av_clpf.experiments.deploying.deploy`), and that model's tabular episodes are its
    prediction. Returns ``{"worlds": {world: metrics}, "models": {W: tabular metrics of W's
    model}}``; ``worlds["tabular"]`` is the run's own model.

    The work is split into :class:`WorldTask` s run on ``config.workers`` processes, which load
    the environment from ``scenario`` (default: the deployment's bundled scenario of that name).
    With ``profile`` (a dict) each world's seconds per phase summed over its tasks
    (:data:`~av_clpf.worlds.timing.PHASES`; ``other``: what no phase claims; ``total``: the
    task seconds) are stored in it under the world's name, with the ``wall`` seconds of the whole
    evaluation, the number of ``workers`` and their ``preload`` seconds (:func:`start_pool`).
    ``pool``: one :func:`start_pool` made for this evaluation (it is closed here); default: one
    started now.
    """
    from av_clpf.experiments.deploying import deploy
    from av_clpf.experiments.pool import run_tasks

    t0 = time.perf_counter()
    config = config or FidelityConfig()
    env = deployment.env
    scenario = scenario or env.name
    if pool is None:
        pool = start_pool(scenario, episodes=episodes, worlds=worlds, config=config)
    results: dict[int, tuple[Any, dict[str, float], float]] = {}
    preload = 0.0
    try:
        _ENVIRONMENTS.setdefault((scenario, None), env)
        policies: dict[str | None, np.ndarray] = {None: np.asarray(deployment.policy)}
        shared = set()  # worlds whose calibrated model is the run's own: scored once
        for w in worlds:
            if w == "tabular":
                continue
            model = _environment(scenario, w)
            if "tabular" in worlds and model.meta.calibration_file == env.meta.calibration_file is not None:
                policies[w] = policies[None]
                shared.add(w)
            else:
                policies[w] = np.asarray(deploy(deployment.spec, deployment.ensemble, model).policy)
        tasks = world_tasks(
            policies,
            scenario,
            episodes=episodes,
            seed=seed,
            tabular_episodes=tabular_episodes,
            worlds=worlds,
            config=config,
            shared=shared,
        )
        for done in run_tasks(pool, list(enumerate(tasks))):
            if done is None:
                continue
            if done.error is not None:
                raise done.error
            if isinstance(done.tag, tuple):  # a preload
                preload += done.value[2]
                continue
            results[done.tag] = done.value
    except BaseException:
        pool.stop()
        raise
    finally:
        pool.close()
    out = _merge(env, tasks, results)
    out["models"].update({w: out["worlds"]["tabular"] for w in shared})
    if profile is not None:
        for world in WORLDS:
            parts = [results[i] for i, task in enumerate(tasks) if task.world == world]
            if not parts:
                continue
            phases: dict[str, float] = {}
            for _, p, _ in parts:
                for k, v in p.items():
                    phases[k] = phases.get(k, 0.0) + v
            profile[world] = profile_block(phases, sum(seconds for _, _, seconds in parts))
        profile["preload"] = round(preload, 3)
        profile["wall"] = round(time.perf_counter() - t0, 3)
        profile["workers"] = pool.slots
    return out


def _merge(env: Environment, tasks: list[WorldTask], results: dict[int, tuple]) -> dict[str, dict]:
    """Each world's metrics from its tasks' results (in episode order), and each model's."""
    from av_clpf.worlds.driving import summarize
    from av_clpf.worlds.sumo_loop import summarize_sumo

    period = float(env.meta.config.decision_period)
    worlds: dict[str, dict] = {}
    models: dict[str, dict] = {}
    for i, task in enumerate(tasks):
        if task.world == "tabular":
            (worlds if task.model is None else models)[task.model or "tabular"] = results[i][0]
    for world, merge in (("highway-env", summarize), ("sumo", summarize_sumo)):
        values = [results[i][0] for i, task in enumerate(tasks) if task.world == world]
        if values:
            worlds[world] = merge([t for v in values for t in v], period)
    return {"worlds": {w: worlds[w] for w in WORLDS if w in worlds}, "models": models}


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
    tail = [f"{k} {profile[k]:.2f} s" for k in ("deploy", "preload", "wall") if k in profile]
    if "workers" in profile:
        tail.append(f"{profile['workers']} worker(s)")
    return "\n".join(lines + ([""] + [", ".join(tail)] if tail else []))


def _columns(result: dict) -> list[tuple[str, dict]]:
    """(heading, metrics) of the table's columns: the run's model, then each world beside the
    model calibrated from it."""
    cols = []
    if "tabular" in result["worlds"]:
        cols.append(("tabular", result["worlds"]["tabular"]))
    for w in WORLDS[1:]:
        if w in result["worlds"]:
            if w in result.get("models", {}):
                cols.append((f"{w} model", result["models"][w]))
            cols.append((w, result["worlds"][w]))
    return cols


def format_table(result: dict, title: str) -> str:
    """Markdown: one row per metric; the run's model, then each world beside its calibrated
    model's prediction and the gap (world - model)."""
    cols = _columns(result)
    gaps = [w for w in WORLDS[1:] if w in result["worlds"] and w in result.get("models", {})]
    head = ["metric", *(h for h, _ in cols), *(f"{w} - model" for w in gaps)]
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in METRICS:
        cells = [m]
        for _, metrics in cols:
            v, ci = metrics.get(m), metrics.get(f"{m}_ci95")
            cells.append("—" if v is None else f"{v:.3f}" + ("" if ci is None else f" ± {ci:.3f}"))
        for w in gaps:
            v, base = result["worlds"][w].get(m), result["models"][w].get(m)
            cells.append("—" if v is None or base is None else f"{v - base:+.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    extra = [
        f"{w}: "
        + ", ".join(
            f"{k} {result['worlds'][w][k]:.3f}"
            for k in ("model_violations", "emergency_brakes", "travel_time")
            if k in result["worlds"][w]
        )
        for w in WORLDS[1:]
        if w in result["worlds"]
    ]
    return "\n".join(lines + [""] + [e for e in extra if not e.endswith(": ")])


def _scenario_file(scenario: str) -> str:
    """The AV scenario file of a name or path, absolute (what workers load)."""
    from av_clpf.scenarios import resolve

    return str(resolve("av", scenario).resolve())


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

    check_executor("local", workers, None)
    from av_clpf.experiments.deploying import load_deployment

    t0 = time.perf_counter()
    config = FidelityConfig(workers=workers)
    # a named scenario's workers start loading it while the run loads (else: once it has)
    pool = (
        None if scenario is None else start_pool(_scenario_file(scenario), episodes=episodes, config=config)
    )
    try:
        dep = load_deployment(run_dir, scenario, domain="av")
    except BaseException:
        if pool is not None:
            pool.stop()
        raise
    seed = dep.spec.seed if seed is None else seed
    phases: dict | None = {"deploy": round(time.perf_counter() - t0, 3)} if profile else None
    scored = fidelity(
        dep,
        episodes=episodes,
        seed=seed,
        tabular_episodes=tabular_episodes,
        scenario=_scenario_file(scenario or dep.spec.scenario),
        config=config,
        profile=phases,
        pool=pool,
    )
    out = {
        "agent": dep.spec.agent,
        "env": dep.env.name,
        "seed": seed,
        "episodes": episodes,
        "tabular_episodes": tabular_episodes,
        **scored,
    }
    if phases is not None:
        out["profile"] = phases
    return out
