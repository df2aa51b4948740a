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


def fidelity(
    deployment: Deployment,
    *,
    episodes: int,
    seed: int,
    tabular_episodes: int = EVAL_EPISODES,
    worlds: tuple[str, ...] = WORLDS,
) -> dict:
    """Score one deployment in the tabular MDP, highway-env and SUMO; returns {world: metrics}."""
    env, policy = deployment.env, deployment.policy
    out: dict[str, dict] = {}
    if "tabular" in worlds:
        out["tabular"] = tabular_rollouts(env, policy, episodes=tabular_episodes, seed=seed)
    if "highway-env" in worlds:
        from av_clpf.worlds.replay import highway_rollouts

        out["highway-env"] = highway_rollouts(env, policy, episodes=episodes, seed=seed)
    if "sumo" in worlds:
        from av_clpf.worlds.sumo_loop import sumo_rollouts

        out["sumo"] = sumo_rollouts(env, policy, episodes=episodes, seed=seed)
    return out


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
) -> dict:
    """The ``fidelity`` command's work: deploy the run, score it in the three worlds."""
    dep = load_deployment(run_dir, scenario, domain="av")
    seed = dep.spec.seed if seed is None else seed
    worlds = fidelity(dep, episodes=episodes, seed=seed, tabular_episodes=tabular_episodes)
    return {
        "agent": dep.spec.agent,
        "env": dep.env.name,
        "seed": seed,
        "episodes": episodes,
        "tabular_episodes": tabular_episodes,
        "worlds": worlds,
    }
