"""``av-clpf supervise``: a person supervises the agent in a window (Algorithm 1 with a person).

:mod:`~av_clpf.supervise.window` is the pygame window (keys, pace, pause, the training screen);
:mod:`~av_clpf.supervise.grid_view` and :mod:`~av_clpf.supervise.road_view` draw a state of
each domain; :mod:`~av_clpf.supervise.session` runs the epochs, writes the feedback log and
resumes from it. Imports the core, :mod:`av_clpf.domains` and the domains' renderers.
"""
