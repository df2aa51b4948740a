"""Gymnasium environments of both domains, registered under the ``av_clpf`` namespace.

``import av_clpf`` registers them (idempotently, as entry-point strings, so nothing heavy is
imported until ``gymnasium.make``)::

    import av_clpf, gymnasium

    env = gymnasium.make("av_clpf/BoxPushing-v0", map="test1", render_mode="rgb_array")
    env = gymnasium.make("av_clpf/SumoIntersection-v0", network="test1", render_mode="rgb_array")

Ids, entry points and variants (``kwargs``):

- ``av_clpf/BoxPushing-v0``: :class:`av_clpf.envs.box_pushing.BoxPushingEnv`;
  ``map`` (bundled name or map file, default ``train``), ``max_steps``, ``config``.
- ``av_clpf/SumoIntersection-v0``: ``av_clpf.worlds.sumo_intersection:SumoIntersectionEnv``
  (it lives with the continuous worlds it drives); ``network`` (default: the bundled
  training network).

Holds the ids and the box-pushing env. May import :mod:`av_clpf.core`, :mod:`gridworld` and the
leaf modules; this ``__init__`` imports only ``gymnasium.envs.registration``.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

ENVS = {
    "av_clpf/BoxPushing-v0": "av_clpf.envs.box_pushing:BoxPushingEnv",
    "av_clpf/SumoIntersection-v0": "av_clpf.worlds.sumo_intersection:SumoIntersectionEnv",
}
"""Environment id -> string entry point (the modules are imported only by ``gymnasium.make``)."""


def register_envs() -> None:
    """Register every id of :data:`ENVS` that is not registered yet (safe to call repeatedly)."""
    for env_id, entry_point in ENVS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point)


register_envs()

__all__ = ["ENVS", "register_envs"]
