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

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.core.evaluation import rollout
from av_clpf.experiments.domains import EVAL_EPISODES
from av_clpf.experiments.study import Deployment, env_rng, load_deployment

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
    out = rollout(env, policy, episodes, env_rng(seed, env.name)).summary()
    for key, part in zip(("c1", "c2"), tabular_parts(env), strict=True):
        counted = rollout(replace(env, constraints=part), policy, episodes, env_rng(seed, env.name))
        out[key] = float(counted.violations.mean())
    return out


def _score(env: Environment, policy: np.ndarray, world: str, episodes: int, seed: int) -> dict:
    """One world's metrics."""
    if world == "tabular":
        return tabular_rollouts(env, policy, episodes=episodes, seed=seed)
    if world == "highway-env":
        from av_clpf.worlds.replay import highway_rollouts

        return highway_rollouts(env, policy, episodes=episodes, seed=seed)
    from av_clpf.worlds.sumo_loop import sumo_rollouts

    return sumo_rollouts(env, policy, episodes=episodes, seed=seed)


def fidelity(
    deployment: Deployment,
    *,
    episodes: int,
    seed: int,
    tabular_episodes: int = EVAL_EPISODES,
    worlds: tuple[str, ...] = WORLDS,
    profile: dict | None = None,
) -> dict:
    """Score one deployment in the tabular MDP, highway-env and SUMO; returns {world: metrics}.

    With ``profile`` (a dict) each world's seconds per phase
    (:data:`~av_clpf.worlds.timing.PHASES`, ``other``: what no phase claims, ``total``: its wall
    time) are stored in it under the world's name.
    """
    from av_clpf.worlds.timing import profiling

    env, policy = deployment.env, deployment.policy
    out: dict[str, dict] = {}
    for world in WORLDS:
        if world not in worlds:
            continue
        n = tabular_episodes if world == "tabular" else episodes
        t0 = time.perf_counter()
        with profiling() as phases:
            out[world] = _score(env, policy, world, n, seed)
        if profile is not None:
            profile[world] = profile_block(phases, time.perf_counter() - t0)
    return out


def profile_block(phases: dict[str, float], total: float) -> dict[str, float]:
    """Seconds per phase in :data:`~av_clpf.worlds.timing.PHASES` order, then ``other`` (the
    rest of ``total``) and ``total`` [s]."""
    from av_clpf.worlds.timing import PHASES

    block = {p: round(phases[p], 3) for p in PHASES if p in phases}
    block["other"] = round(total - sum(phases.values()), 3)
    block["total"] = round(total, 3)
    return block


def format_profile(profile: dict[str, dict[str, float]]) -> str:
    """Markdown: seconds per phase (rows) and world (columns)."""
    worlds = [w for w in WORLDS if w in profile]
    rows = list(dict.fromkeys(p for w in worlds for p in profile[w] if p not in ("other", "total")))
    head = ["phase [s]", *worlds]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in [*rows, "other", "total"]:
        cells = [f"{profile[w][p]:.2f}" if p in profile[w] else "—" for w in worlds]
        lines.append("| " + " | ".join([p, *cells]) + " |")
    return "\n".join(lines)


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
    profile: bool = False,
) -> dict:
    """The ``fidelity`` command's work: deploy the run, score it in the three worlds (with
    ``profile``, also seconds per phase and world: ``profile``, :func:`fidelity`)."""
    dep = load_deployment(run_dir, scenario, domain="av")
    seed = dep.spec.seed if seed is None else seed
    phases: dict | None = {} if profile else None
    worlds = fidelity(dep, episodes=episodes, seed=seed, tabular_episodes=tabular_episodes, profile=phases)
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
