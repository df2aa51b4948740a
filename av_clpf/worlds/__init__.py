"""The continuous AV worlds: where a tabular AV policy drives a car (paper Section VI-A-2).

Pipeline, in module order:

- :mod:`~av_clpf.worlds.grounding`: continuous driving state <-> the discrete AV MDP, and the
  constraints measured in metres and m/s^2 (shared by both worlds);
- :mod:`~av_clpf.worlds.lane`, :mod:`~av_clpf.worlds.road_network`,
  :mod:`~av_clpf.worlds.road`, :mod:`~av_clpf.worlds.kinematics`,
  :mod:`~av_clpf.worlds.tracking`: a SUMO network lifted to highway-env (lanes, the road
  network, the road vehicles drive on, their kinematics and steering, lane tracking; split as
  highway-env's ``road/lane.py``, ``road/road.py``, ``vehicle/kinematics.py``);
- :mod:`~av_clpf.worlds.traffic`: IDM traffic on it that yields by SUMO's link states;
- :mod:`~av_clpf.worlds.sumo_intersection`: that world as the gymnasium env
  ``av_clpf/SumoIntersection-v0``;
- :mod:`~av_clpf.worlds.replay`: a deployed policy driven in it (rollouts, video frames);
- :mod:`~av_clpf.worlds.sumo_loop`: the same policy commanding a car in SUMO itself (libsumo);
- :mod:`~av_clpf.worlds.graphics`: H x W x 3 frames of the highway-env scene;
- :mod:`~av_clpf.worlds.timing`: seconds per phase of the worlds (``av-clpf fidelity --profile``).

May import: :mod:`av_clpf.core`, the tabular AV domain :mod:`av_clpf.road`, and the leaf
modules (:mod:`av_clpf.errors`, :mod:`av_clpf.progress`, :mod:`av_clpf.scenarios`). Never
:mod:`av_clpf.experiments` or :mod:`av_clpf.commands` (above it); nothing here is imported by
``import av_clpf`` (highway-env, pygame and libsumo load only when a world is used).
"""
