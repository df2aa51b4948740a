"""The MB-CLPF core (paper Sections IV and V), which knows no domain.

A domain hands it an :class:`~av_clpf.core.domain.Environment`; from there, in pipeline order:
:mod:`~av_clpf.core.mdp` (tabular MDPs, ``[S, A, K]`` successor arrays), :mod:`~av_clpf.core.solvers`
(VI, MPI, PI, MOMDP, LMDP), :mod:`~av_clpf.core.lookahead` (eq. 8's h-step look-ahead: CV^h and
its occupancy weights, the one home of both), :mod:`~av_clpf.core.episodes` (the one vectorised
episode loop), :mod:`~av_clpf.core.human` (the simulated human, eqs. 3-5),
:mod:`~av_clpf.core.feedback` (interventions collected and aggregated),
:mod:`~av_clpf.core.feedback_log` (feedback as JSON Lines, and learning from it),
:mod:`~av_clpf.core.models` and :mod:`~av_clpf.core.ensemble` (C_theta1, I_theta2, eqs. 7-16),
:mod:`~av_clpf.core.training` (Algorithm 1), :mod:`~av_clpf.core.deployment` (the LMDP [-C-hat, R]) and
:mod:`~av_clpf.core.evaluation` (Table II's rollouts); :mod:`~av_clpf.core.config` holds every
setting, :mod:`~av_clpf.core.agents` the agent keys, :mod:`~av_clpf.core.metrics` the scores.

May import only the leaf modules :mod:`av_clpf.errors`, :mod:`av_clpf.progress` and
:mod:`av_clpf.files` (atomic writes of a feedback log's policies): never a domain, a world, the
experiments or the CLI.
"""
