"""Gymnasium environments of both domains, registered under the ``av_clpf`` namespace.

``import av_clpf`` registers them (idempotently, as entry-point strings, so nothing heavy is
imported until ``gymnasium.make``)::

    import av_clpf, gymnasium

    env = gymnasium.make("av_clpf/BoxPushing-v0", map="test1", render_mode="rgb_array")
    env = gymnasium.make("av_clpf/SumoIntersection-v0", network="test1", render_mode="rgb_array")

Ids, entry points and variants (``kwargs``):

- ``av_clpf/BoxPushing-v0``: :class:`av_clpf.envs.box_pushing.BoxPushingEnv`;
  ``map`` (bundled name or map file, default ``train``), ``observation``, ``max_steps``,
  ``config``.
- ``av_clpf/SumoIntersection-v0``: ``av_clpf.worlds.sumo_intersection:SumoIntersectionEnv``
  (it lives with the continuous worlds it drives); ``network`` (default: the bundled
  training network), ``observation``, ``config``.

Both follow one rule for an invalid action and offer ``action_masks()``
(:mod:`av_clpf.envs.masking`), and observe the state index or the paper's state tuple
(:mod:`av_clpf.envs.observations`). Each id is registered with a ``TimeLimit`` of
:data:`MAX_EPISODE_STEPS`, the episode cap T of its default scenario; the envs also end an
episode at their own scenario's T, so the earlier of the two applies (pass
``max_episode_steps=`` to ``gymnasium.make`` for another limit).

Holds the ids, the box-pushing env and what both envs share (``masking``, ``observations``:
leaf modules on numpy and gymnasium). May import :mod:`av_clpf.core`, :mod:`gridworld` and the
leaf modules; this ``__init__`` imports only ``gymnasium.envs.registration``.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

ENVS = {
    "av_clpf/BoxPushing-v0": "av_clpf.envs.box_pushing:BoxPushingEnv",
    "av_clpf/SumoIntersection-v0": "av_clpf.worlds.sumo_intersection:SumoIntersectionEnv",
}
"""Environment id -> string entry point (the modules are imported only by ``gymnasium.make``)."""
MAX_EPISODE_STEPS = {"av_clpf/BoxPushing-v0": 100, "av_clpf/SumoIntersection-v0": 717}
"""Environment id -> the registered ``TimeLimit`` [steps]: the episode cap T of the default
scenario (``BoxPushingConfig.max_steps``; the ``train`` network's T, twice its slowest shortest
trip), written here so that registering imports neither domain; ``tests/test_envs.py`` checks
both against their source."""


def register_envs() -> None:
    """Register every id of :data:`ENVS` that is not registered yet (safe to call repeatedly)."""
    for env_id, entry_point in ENVS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point, max_episode_steps=MAX_EPISODE_STEPS[env_id])


register_envs()

__all__ = ["ENVS", "MAX_EPISODE_STEPS", "register_envs"]
