"""Studies: train agents, deploy them on environments, score them (Tables I and II).

Each (agent) job trains on the training scenario and evaluates on every scenario; jobs run on
the process pool (:mod:`av_clpf.experiments.pool`), each with a fixed seed, so results do not
depend on how many run at once. Finished runs are kept under ``OUT/runs/`` and reused on a
rerun. :func:`load_deployment` is what ``render``, ``sumo-eval`` and ``fidelity`` play.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from av_clpf.core.agents import agent_prior
from av_clpf.core.config import DeployConfig, HumanConfig, TrainConfig
from av_clpf.core.deployment import deployment_policy
from av_clpf.core.domain import Environment
from av_clpf.core.ensemble import ConstraintEnsemble
from av_clpf.core.evaluation import constraint_scores, exact_evaluation, minimum_violations, rollout
from av_clpf.core.metrics import fit_diagnostic
from av_clpf.core.training import train_agent
from av_clpf.experiments.deploying import agent_constraints, deploy, env_rng
from av_clpf.experiments.domains import EVAL_EPISODES, load_environment
from av_clpf.experiments.pool import make_pool, run_tasks
from av_clpf.experiments.runs import RunSpec, is_complete, load_run, save_run
from av_clpf.progress import Progress

ENV_CACHE_SIZE = 12
"""Environments one process keeps loaded, with their fewest-violations map: a pool worker runs
cell after cell on the same scenarios (a study's train and tests, both domains) [environments]."""
_ENVS: OrderedDict[tuple, tuple[Environment, dict]] = OrderedDict()


def study_environment(domain: str, scenario: str, human: HumanConfig) -> Environment:
    """:func:`~av_clpf.experiments.domains.load_environment`, loaded once per process: the same
    scenario file (path, size and modification time) and human give the same environment, so a
    cell reuses what an earlier cell of the process built (and the per-environment values cached
    on it: phi of every pair, the fewest violations possible)."""
    from av_clpf.scenarios import resolve

    try:
        stat = resolve(domain, scenario).stat()
        key = (domain, scenario, human, stat.st_size, stat.st_mtime_ns)
    except (OSError, ValueError):
        return load_environment(domain, scenario, human=human)
    if key in _ENVS:
        _ENVS.move_to_end(key)
        return _ENVS[key][0]
    env = load_environment(domain, scenario, human=human)
    _ENVS[key] = (env, {})
    while len(_ENVS) > ENV_CACHE_SIZE:
        _ENVS.popitem(last=False)
    return env


def fewest_violations(env: Environment) -> np.ndarray:
    """:func:`~av_clpf.core.evaluation.minimum_violations` of ``env``, computed once for an
    environment of :func:`study_environment`."""
    for cached, memo in _ENVS.values():
        if cached is env:
            if "min_violations" not in memo:
                memo["min_violations"] = minimum_violations(env)
            return memo["min_violations"]
    return minimum_violations(env)


def evaluate_agent(
    env: Environment,
    agent: str,
    ensemble: ConstraintEnsemble | None,
    deploy: DeployConfig,
    episodes: int,
    seed: int,
) -> dict:
    """Deployment metrics (Table II: violations, reward, goal-reach rate ``success``, ``steps`` and
    the fewest violations possible from the same starts, ``min_violations``), their exact
    expectations from the same starts (``*_exact``, :func:`~av_clpf.core.evaluation.exact_evaluation`)
    and constraint scores (Table I's C Acc) on one environment."""
    c_hat = agent_constraints(agent, ensemble, env, deploy)
    policy = deployment_policy(env.mdp, c_hat, deploy)
    played = rollout(env, policy, episodes, env_rng(seed, env.name))
    out = played.summary()
    out.update(exact_evaluation(env, policy, played.starts))  # beside the Monte-Carlo means
    out["min_violations"] = float(fewest_violations(env)[played.starts].mean()) if episodes else float("nan")
    scored = np.zeros(env.constraints.shape) if c_hat is None else c_hat
    out.update(constraint_scores(env, scored, deploy.threshold))
    return out


def world_scores(
    spec: RunSpec,
    ensemble: ConstraintEnsemble | None,
    scenario: str,
    worlds: Sequence[str],
    episodes: int,
    tabular_episodes: int,
) -> dict:
    """Table II in the continuous worlds for one AV env: ``{W: {"world": W's metrics over
    ``episodes`` episodes, "model": the tabular metrics of the network's model calibrated from
    W}}``, the run deployed on that model (:func:`~av_clpf.experiments.fidelity.fidelity`, in
    this process)."""
    from av_clpf.experiments.fidelity import FidelityConfig, fidelity
    from av_clpf.scenarios import resolve

    env = study_environment(spec.domain, scenario, spec.human)
    scored = fidelity(
        deploy(spec, ensemble, env),
        episodes=episodes,
        seed=spec.seed,
        tabular_episodes=tabular_episodes,
        worlds=tuple(worlds),
        scenario=str(resolve("av", scenario).resolve()),
        config=FidelityConfig(workers=1),
    )
    return {w: {"world": scored["worlds"][w], "model": scored["models"][w]} for w in worlds}


def env_keys(domain: str, scenarios: Sequence[str]) -> tuple[str, ...]:
    """Result keys of scenarios: their file stems, prefixed by the folder where stems collide."""
    from av_clpf.scenarios import resolve, scenario_name

    paths = [resolve(domain, s) for s in scenarios]
    stems = [scenario_name(p) for p in paths]
    keys = [f"{p.parent.name}-{k}" if stems.count(k) > 1 else k for p, k in zip(paths, stems, strict=True)]
    if len(set(keys)) < len(keys):
        keys = [f"{k}-{i}" if keys.count(k) > 1 else k for i, k in enumerate(keys)]
    return tuple(keys)


def slug(agent: str) -> str:
    """A file-system-safe directory name for an agent key."""
    return re.sub(r"[^A-Za-z0-9.=-]+", "_", agent).strip("_")


@dataclass(frozen=True)
class Job:
    """Train one agent and evaluate it on every environment of a study."""

    spec: RunSpec
    envs: tuple[str, ...]
    env_keys: tuple[str, ...]
    episodes: int
    run_dir: str
    cautions: tuple[str, ...] = ()
    """Further deployments by ``DeployConfig.caution``, each evaluated on every env too."""
    worlds: tuple[str, ...] = ()
    """AV: continuous worlds the deployment also drives in on every env (:func:`world_scores`)."""
    world_episodes: int = 0
    """Episodes per env and world [episodes]."""


def run_job(job: Job) -> dict:
    """Train (or reuse a finished run) and evaluate; returns the agent's summary entry: per-epoch
    metrics, per-env evaluation and, for a learner, the fit diagnostic of its run."""
    spec = job.spec
    run_dir = Path(job.run_dir)
    if is_complete(run_dir, spec):
        spec, ensemble, epochs = load_run(run_dir)
    else:
        env = study_environment(spec.domain, spec.scenario, spec.human)
        result = train_agent(env, spec.agent, spec.human, spec.train, spec.seed, progress=False)
        save_run(run_dir, spec, result)
        ensemble, epochs = result.ensemble, result.epochs
    envs = {}
    for name, key in zip(job.envs, job.env_keys, strict=True):
        env = study_environment(spec.domain, name, spec.human)
        envs[key] = evaluate_agent(env, spec.agent, ensemble, spec.deploy, job.episodes, spec.seed)
        if job.worlds:
            envs[key]["worlds"] = world_scores(
                spec, ensemble, name, job.worlds, job.world_episodes, job.episodes
            )
    out: dict = {"epochs": epochs, "envs": envs}
    if ensemble is not None:
        out["diagnostic"] = fit_diagnostic(epochs)
    if job.cautions:
        out["deployments"] = {}
        for caution in job.cautions:
            deploy = replace(spec.deploy, caution=caution)
            out["deployments"][caution] = {
                key: evaluate_agent(
                    study_environment(spec.domain, name, spec.human),
                    spec.agent,
                    ensemble,
                    deploy,
                    job.episodes,
                    spec.seed,
                )
                for name, key in zip(job.envs, job.env_keys, strict=True)
            }
    return out


def job_cost(spec: RunSpec) -> float:
    """A training run's relative cost: ensemble members times their largest horizon (the fit and
    the occupancy weights grow with both); 0 for the baselines, which do not train."""
    from av_clpf.core.ensemble import member_horizons

    prior = agent_prior(spec.agent)
    if prior is None:
        return 0.0
    horizons, _ = member_horizons(prior, spec.train.learner)
    return float(len(horizons) * horizons.max())


def run_jobs(
    jobs: Sequence[Job], workers: int | None, desc: str, on_idle: Callable[[], None] | None = None
) -> dict[str, dict]:
    """Run jobs on ``workers`` local processes (default: a core each, at most one per job; inline
    when that is 1); keyed by agent.

    The costliest jobs start first (:func:`job_cost`), so the last to finish are short; every job
    has its own seed, so the order changes no number. The first job that fails stops the others
    and raises its error. ``on_idle`` is called once, when fewer jobs are left than workers (a
    core is free from then on).
    """
    results: dict[str, dict] = {}
    pool = make_pool(run_job, "local", workers, None, len(jobs), warm=True)
    ordered = sorted(jobs, key=lambda j: job_cost(j.spec), reverse=True)  # stable among equals
    try:
        with Progress(len(jobs), desc, lines=pool.slots > 1) as progress:
            for done in run_tasks(pool, [(j.spec.agent, j) for j in ordered]):
                if done is None:
                    continue
                if done.error is not None:
                    raise done.error
                results[done.tag] = done.value
                progress.advance(message=f"{done.tag} done ({len(results)}/{len(jobs)})")
                if on_idle is not None and len(jobs) - len(results) < pool.slots:
                    on_idle()
                    on_idle = None
    except BaseException:
        pool.stop()
        raise
    pool.close()
    return {j.spec.agent: results[j.spec.agent] for j in jobs}


def study(
    domain: str,
    train: str,
    tests: Sequence[str],
    agents: Sequence[str],
    out: Path,
    *,
    seed: int = 0,
    episodes: int = EVAL_EPISODES,
    human: HumanConfig,
    train_config: TrainConfig,
    deploy: DeployConfig,
    workers: int | None = None,
    worlds: Sequence[str] = (),
    world_episodes: int = 0,
    on_idle: Callable[[], None] | None = None,
) -> dict:
    """Train every agent on ``train`` and evaluate it on ``train`` and each test scenario (AV:
    also driven in each of ``worlds``, ``world_episodes`` episodes per env, :func:`world_scores`).
    ``on_idle``: as in :func:`run_jobs`.

    Returns the ``summary.json`` dict. Agent keys are validated before any work starts.
    """
    for a in agents:
        agent_prior(a)
    env_names = (train, *tests)
    keys = env_keys(domain, env_names)
    jobs = [
        Job(
            RunSpec(domain, train, a, seed, human, train_config, deploy),
            env_names,
            keys,
            episodes,
            str(Path(out) / "runs" / slug(a)),
            worlds=tuple(worlds),
            world_episodes=world_episodes,
        )
        for a in agents
    ]
    agents_out = run_jobs(jobs, workers, f"{domain} agents", on_idle)
    return {
        "domain": domain,
        "train_env": keys[0],
        "test_envs": list(keys[1:]),
        "seed": seed,
        "episodes": episodes,
        "human": {"eps": human.eps, "horizon": human.horizon, "beta": list(human.beta)},
        "agents": agents_out,
    }
