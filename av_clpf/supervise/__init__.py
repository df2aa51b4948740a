"""``av-clpf supervise``: a person supervises the agent in a window (Algorithm 1 with a person).

- :mod:`~av_clpf.supervise.config`: a session's budget and the window's pace (no pygame);
- :mod:`~av_clpf.supervise.window`: the pygame window (keys, pace, pause, the training screen);
- :mod:`~av_clpf.supervise.grid_view`, :mod:`~av_clpf.supervise.road_view`: a state of each
  domain drawn for the window (the grid renderer; the highway-env scene on the SUMO geometry);
- :mod:`~av_clpf.supervise.session`: the epochs with the person as the feedback source, the
  feedback log, and resuming from it.

May import the core, both domains, the continuous worlds, :mod:`av_clpf.experiments` (the
domain registry, run directories) and the leaf modules; never :mod:`av_clpf.commands` or
:mod:`av_clpf.cli`. Nothing here is imported by ``import av_clpf`` (pygame loads only when a
session starts).
"""
