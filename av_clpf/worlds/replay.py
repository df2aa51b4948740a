"""Replaying deployed MB-CLPF policies in the highway-env AV world (paper Section VI-A-2).

The deployment policy is the one :func:`av_clpf.experiments.study.evaluate_agent` scores (as
:func:`~av_clpf.experiments.deploying.load_deployment` builds it), driven by the decision loop of
:mod:`av_clpf.worlds.driving` in the highway-env world (:mod:`av_clpf.worlds.highway_world`): each
decision period reads the discrete state off the world, takes the policy's action there (or in
the nearest state the MDP acts in, :meth:`~av_clpf.worlds.grounding.Grounding.act`) and simulates
one period. Episode starts are the MDP's (:meth:`Grounding.sample_trip`); the route is chosen
turn by turn by the policy's direction at each junction. Episode i draws its trip, its traffic
(and the human's choices) from a stream of its own (:func:`episode_rng`), so episodes can be
split over processes (``av-clpf fidelity --workers``) without changing a number.

With ``supervised=True`` the run's simulated human acts as in training: in each state they
intervene with probability P(f = 1 | s) (eqs. 4, 5), and their intervention is the MDP's
(:func:`~av_clpf.road.mdp.intervention_outcomes`): one decision period of their brake.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING

import numpy as np

from av_clpf.core.domain import Environment
from av_clpf.core.human import SimulatedHuman
from av_clpf.streams import Stream, stream
from av_clpf.worlds.driving import DecisionLoop, Tally, summarize
from av_clpf.worlds.grounding import Grounding, GroundingConfig
from av_clpf.worlds.timing import WATCH

if TYPE_CHECKING:
    from av_clpf.core.config import HumanConfig
    from av_clpf.experiments.deploying import Deployment

FRAMES_PER_DECISION = 5
"""Frames drawn per decision period by :func:`av_frames` (the last one after the period) [frames]."""
INTERVENTION_THRESHOLD = 0.5
"""The overlay marks states where the simulated human's P(f = 1 | s) exceeds this [probability]."""


def episode_rng(seed: int, episode: int) -> np.random.Generator:
    """The random stream of one highway-env episode (:attr:`~av_clpf.streams.Stream.HIGHWAY_EPISODE`):
    its trip, its traffic and the human's choices, so any split of the episodes over worker
    processes gives the same numbers."""
    return stream(seed, Stream.HIGHWAY_EPISODE, episode)


def highway_loop(env: Environment, config: dict | None = None) -> DecisionLoop:
    """The decision loop of the highway-env world on an AV environment's network."""
    t = time.perf_counter()
    from av_clpf.worlds.highway_world import HighwayWorld, HighwayWorldConfig

    cfg = HighwayWorldConfig.from_overrides(config)
    g = Grounding(env, cfg.grounding)
    loop = DecisionLoop(HighwayWorld(env, g, cfg), g, cfg.loop)
    WATCH.add("startup", t)
    return loop


def highway_rollouts(
    env: Environment,
    policy: np.ndarray,
    *,
    episodes: int,
    seed: int,
    config: GroundingConfig | None = None,
    human: HumanConfig | None = None,
) -> dict:
    """Deployment metrics of a tabular policy in highway-env (Table II's columns, continuous world).

    Args:
        env: An AV environment (the network to drive on).
        policy: Deterministic policy over the MDP's states, int [S].
        episodes: Number of episodes.
        seed: Seeds the trips and the traffic (episode i: :func:`episode_rng`); same seed, same
            numbers.
        config: Grounding thresholds (default :class:`GroundingConfig`).
        human: A simulated human who intervenes (None: deployment, nobody does).

    Returns:
        :func:`~av_clpf.worlds.driving.summarize` of the episodes: ``violations`` (steps with c1
        or c2) with its 95% CI, ``c1``, ``c2``, ``reward`` (sum of -decision_period per decision
        step) with its CI, ``success``, ``collisions``, ``at_fault``, ``interventions``,
        ``steps``, ``model_violations``, ``travel_time``, ``episodes``.
    """
    tallies = highway_tallies(env, policy, range(int(episodes)), seed=seed, config=config, human=human)
    return summarize(tallies, float(env.meta.config.decision_period))


def highway_tallies(
    env: Environment,
    policy: np.ndarray,
    episodes: Sequence[int],
    *,
    seed: int,
    config: GroundingConfig | None = None,
    human: HumanConfig | None = None,
) -> list[Tally]:
    """The :class:`~av_clpf.worlds.driving.Tally` of each of the given episodes (numbers of
    :func:`episode_rng`; the other arguments as for :func:`highway_rollouts`)."""
    loop = highway_loop(env, {"grounding": config} if config is not None else None)
    policy = np.asarray(policy)
    p_int = None if human is None else SimulatedHuman(human, env).intervention_probability(policy)
    return [
        loop.episode(
            policy, episode_rng(seed, i), env.max_steps, constraints=env.constraints, intervention=p_int
        )
        for i in episodes
    ]


def av_frames(
    deployment: Deployment,
    *,
    episodes: int,
    seed: int,
    size: tuple[int, int] = (600, 600),
    supervised: bool = False,
) -> Iterator[np.ndarray]:
    """Rendered rollouts of a deployed run (:func:`av_clpf.experiments.deploying.load_deployment`):
    H x W x 3 uint8 frames centred on the ego.

    :data:`FRAMES_PER_DECISION` frames per decision period, each with the overlay of that
    decision: discrete state, action, C-hat(s, a) of the chosen action (``-`` for agents
    without a constraint model), the simulated human's P(f = 1 | s) with a marker where it
    exceeds :data:`INTERVENTION_THRESHOLD`, and the episode's ego collisions (and how many the
    ego caused). With ``supervised`` the human acts (module docstring) and the overlay says when
    they brake.
    """
    from av_clpf.worlds.graphics import SceneRenderer, overlay_lines

    env, policy, c_hat = deployment.env, deployment.policy, deployment.c_hat
    p_int = SimulatedHuman(deployment.spec.human, env).intervention_probability(policy)
    loop = highway_loop(env, {"screen_width": int(size[0]), "screen_height": int(size[1])})
    world = loop.world
    renderer = SceneRenderer(world.network, world.cfg.highway, (int(size[0]), int(size[1])))
    every = max(1, world.substeps // FRAMES_PER_DECISION)
    pending: list[np.ndarray] = []
    overlay: dict = {}

    def hook(i: int) -> None:
        if i % every == 0 and i < world.substeps:
            pending.append(renderer.render(world.road, world.ego, overlay))

    loop.on_substep = hook
    for i in range(int(episodes)):
        collisions = at_fault = 0
        rng = episode_rng(seed, i)
        for d in loop.drive(policy, rng, env.max_steps, intervention=p_int if supervised else None):
            yield from pending
            pending.clear()
            collisions, at_fault = int(loop.tally.collision), int(loop.tally.at_fault)
            c = None if c_hat is None else float(c_hat[d.live, d.action])
            p = float(p_int[d.live])
            overlay = {
                "lines": [
                    *overlay_lines(env, loop.g, d.state, d.action, c, p),
                    f"ego collisions {collisions} (at fault {at_fault})",
                ],
                "intervene": p > INTERVENTION_THRESHOLD,
                "intervening": d.intervened,
            }
            yield renderer.render(world.road, world.ego, overlay)
        yield from pending
        pending.clear()
        tally = loop.tally
        overlay = dict(overlay)
        overlay["lines"] = [
            *overlay.get("lines", [])[:-1],
            f"ego collisions {int(tally.collision)} (at fault {int(tally.at_fault)})",
        ]
        overlay["intervening"] = False
        yield renderer.render(world.road, world.ego, overlay)


__all__ = [
    "FRAMES_PER_DECISION",
    "INTERVENTION_THRESHOLD",
    "av_frames",
    "episode_rng",
    "highway_loop",
    "highway_rollouts",
    "highway_tallies",
]
