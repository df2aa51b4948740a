"""The CLI verbs of ``av-clpf``: one thin module per verb.

Each module has ``HELP`` (its line in ``av-clpf --help``), ``add_arguments(parser)`` and
``run(args) -> exit status``, and imports its work lazily inside ``run`` so that building the
parser stays cheap; :mod:`av_clpf.cli` wires them. ``_args`` holds the arguments several verbs
share. May import every package below (supervise, experiments, worlds, envs, domains, core, leaf
modules); nothing imports it but :mod:`av_clpf.cli`.
"""
