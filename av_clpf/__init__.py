"""av-clpf: MB-CLPF (model-based constraint learning from proactive feedback) as a study kit.

``import av_clpf`` registers the gymnasium ids ``av_clpf/BoxPushing-v0`` and
``av_clpf/SumoIntersection-v0`` (entry-point strings: torch, highway-env and SUMO load only when
an env is made). The tree follows the pipeline, bottom to top; a package imports only from the
layers below it (``tests/test_layout.py`` checks this and that there are no import cycles):

- leaf modules: ``errors`` (one-line input errors), ``progress`` (the one progress display),
  ``files`` (atomic writes, the output-directory lock), ``scenarios`` (bundled scenarios,
  name and file resolution), ``video`` (frames -> mp4/gif); in a wheel, ``data/scenarios``
  holds the checkout's top-level ``scenarios/`` (the build's force-include);
- ``core/``: the MB-CLPF core (MDPs, solvers, the human, models, training, deployment,
  evaluation); it knows no domain;
- the domains, each lowered to :class:`~av_clpf.core.domain.Environment`: ``gridworld``
  (box-pushing maps, a top-level package) and ``road/`` (the tabular AV domain on SUMO networks);
- ``worlds/``: the continuous AV worlds (grounding, highway-env lift and traffic, SUMO closed
  loop, replay, graphics);
- ``envs/``: the gymnasium ids and the box-pushing env;
- ``experiments/``: the domain registry, run directories, train-and-score studies, the process
  pool, reproduce, batch sweeps, reports, benchmarks, fidelity;
- ``commands/``: one thin module per CLI verb, wired by ``cli``.
"""

from __future__ import annotations

from av_clpf.envs import register_envs

register_envs()

__all__ = ["register_envs"]
