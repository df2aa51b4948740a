"""Replaying deployed MB-CLPF policies in the highway-env AV world (paper Section VI-A-2).

The deployment policy is the one :func:`av_clpf.experiment.evaluate_agent` scores (as
:func:`~av_clpf.experiment.load_deployment` builds it), driven in
:class:`~av_clpf.envs.sumo_intersection.SumoIntersectionEnv`: each decision step
reads the discrete state off the world, takes the policy's action there (or in the nearest state
the MDP acts in, :meth:`~av_clpf.road.grounding.Grounding.act`) and simulates one decision
period. Episode starts are the MDP's (:meth:`Grounding.sample_trip`); the route is chosen turn
by turn by the policy's direction at each junction.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.core.evaluation import episode_summary
from av_clpf.core.human import SimulatedHuman
from av_clpf.worlds.grounding import GroundingConfig

if TYPE_CHECKING:
    from av_clpf.experiments.study import Deployment

FRAMES_PER_DECISION = 5
"""Frames drawn per decision period by :func:`av_frames` (the last one after the period) [frames]."""
INTERVENTION_THRESHOLD = 0.5
"""The overlay marks states where the simulated human's P(f = 1 | s) exceeds this [probability]."""


def _make_env(env: Environment, render_mode: str | None = None, overrides: dict | None = None):
    from av_clpf.worlds.sumo_intersection import SumoIntersectionEnv

    return SumoIntersectionEnv(env, render_mode=render_mode, config=overrides)


def highway_rollouts(
    env: Environment,
    policy: np.ndarray,
    *,
    episodes: int,
    seed: int,
    config: GroundingConfig | None = None,
) -> dict:
    """Deployment metrics of a tabular policy in highway-env (Table II's columns, continuous world).

    Args:
        env: An AV environment (the network to drive on).
        policy: Deterministic policy over the MDP's states, int [S].
        episodes: Number of episodes.
        seed: Seeds the env once (episodes then continue its stream): same seed, same numbers.
        config: Grounding thresholds (default :class:`GroundingConfig`).

    Returns:
        ``violations``/``violations_ci95`` (steps with c1 or c2 per episode, mean and 95% CI),
        ``c1``, ``c2`` (per-episode means), ``reward``/``reward_ci95`` (sum of
        -decision_period per decision step), ``success`` (fraction reaching the goal),
        ``collisions`` (per episode), ``steps`` (mean decisions), ``episodes``.
    """
    hw = _make_env(env, overrides={"grounding": config} if config is not None else None)
    g = hw.grounding
    policy = np.asarray(policy)
    viol, c1s, c2s, rewards, success, crashes, steps = ([] for _ in range(7))
    for ep in range(int(episodes)):
        state, _ = hw.reset(seed=int(seed) if ep == 0 else None)
        n_v = n1 = n2 = n = 0
        ret = 0.0
        done = False
        info: dict = {}
        while not done:
            action, _ = g.act(policy, state)
            state, reward, terminated, truncated, info = hw.step(action)
            n += 1
            ret += reward
            n1 += info["c1"]
            n2 += info["c2"]
            n_v += info["c1"] or info["c2"]
            done = terminated or truncated
        viol.append(n_v)
        c1s.append(n1)
        c2s.append(n2)
        rewards.append(ret)
        crashes.append(float(info.get("collision", False)))
        success.append(float(g.goal_reached(state) and not info.get("collision", False)))
        steps.append(n)
    return episode_summary(
        np.array(viol, np.float64),
        np.array(rewards, np.float64),
        c1=c1s,
        c2=c2s,
        success=success,
        collisions=crashes,
        steps=steps,
    )


def av_frames(
    deployment: Deployment,
    *,
    episodes: int,
    seed: int,
    size: tuple[int, int] = (600, 600),
) -> Iterator[np.ndarray]:
    """Rendered rollouts of a deployed run (:func:`av_clpf.experiment.load_deployment`):
    H x W x 3 uint8 frames centred on the ego.

    :data:`FRAMES_PER_DECISION` frames per decision period, each with the overlay of that
    decision: discrete state, action, C-hat(s, a) of the chosen action (``-`` for agents
    without a constraint model), and the simulated human's P(f = 1 | s) with a marker where it
    exceeds :data:`INTERVENTION_THRESHOLD`.
    """
    from av_clpf.worlds.graphics import SceneRenderer, overlay_lines

    env, policy, c_hat = deployment.env, deployment.policy, deployment.c_hat
    p_int = SimulatedHuman(deployment.spec.human, env).intervention_probability(policy)
    width, height = int(size[0]), int(size[1])
    hw = _make_env(env, "rgb_array", {"screen_width": width, "screen_height": height})
    g = hw.grounding
    renderer = SceneRenderer(hw.network, hw.cfg.highway, (width, height))
    hw.frame_every = max(1, hw.substeps // FRAMES_PER_DECISION)
    pending: list[np.ndarray] = []
    overlay: dict = {}

    def hook(e) -> None:
        pending.append(renderer.render(e.road, e.ego, overlay))

    hw.frame_hook = hook
    for ep in range(int(episodes)):
        state, _ = hw.reset(seed=int(seed) if ep == 0 else None)
        done = False
        while not done:
            action, live = g.act(policy, state)
            c = None if c_hat is None else float(c_hat[live, action])
            p = float(p_int[live])
            overlay = {
                "lines": overlay_lines(hw, state, action, c, p),
                "intervene": p > INTERVENTION_THRESHOLD,
            }
            yield renderer.render(hw.road, hw.ego, overlay)
            pending.clear()
            state, _, terminated, truncated, _ = hw.step(action)
            yield from pending
            pending.clear()
            done = terminated or truncated
        yield renderer.render(hw.road, hw.ego, overlay)


__all__ = ["FRAMES_PER_DECISION", "INTERVENTION_THRESHOLD", "av_frames", "highway_rollouts"]
