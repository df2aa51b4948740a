"""Gymnasium environments of both domains, registered under the ``av_clpf`` namespace.

Importing this module registers them (idempotently)::

    import gymnasium
    import av_clpf.envs  # noqa: F401  (registers av_clpf/*)

    env = gymnasium.make("av_clpf/BoxPushing-v0", map="test1", render_mode="rgb_array")
    env = gymnasium.make("av_clpf/SumoIntersection-v0", render_mode="rgb_array")

or, without the import, with gymnasium's ``module:id`` form, which imports the module first:
``gymnasium.make("av_clpf.envs:av_clpf/BoxPushing-v0")``. (Gymnasium 1.x no longer loads
``gymnasium.envs`` entry points, so a plain ``import gymnasium`` does not register them.)

Ids, entry points and variants (``kwargs``):

- ``av_clpf/BoxPushing-v0``: :class:`av_clpf.envs.box_pushing.BoxPushingEnv`;
  ``map`` (bundled name or ``.map`` file, default ``train``), ``max_steps``, ``config``.
- ``av_clpf/SumoIntersection-v0``: ``av_clpf.worlds.sumo_intersection:SumoIntersectionEnv``;
  ``network`` (default: the bundled training network).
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
