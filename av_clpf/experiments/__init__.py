"""Experiments: trained agents scored on environments, whole studies, and their reports.

- :mod:`~av_clpf.experiments.domains`: the registry, one home per domain setting (bundled
  scenarios, the human's true horizon, epochs, the paper's agents), the loader and the
  state decoder;
- :mod:`~av_clpf.experiments.runs`: run directories (a trained agent on disk);
- :mod:`~av_clpf.experiments.offline`: training from feedback logs, and writing the simulated
  human's (``train --feedback``, ``--log-feedback``);
- :mod:`~av_clpf.experiments.study`: train-and-score jobs, a study over agents, deployments;
- :mod:`~av_clpf.experiments.pool`: the one process-pool engine (inline, local, Ray);
- :mod:`~av_clpf.experiments.reproduce`: the paper's tables for one domain, or all of them;
- :mod:`~av_clpf.experiments.batch`: sweeps of cells, resumable;
- :mod:`~av_clpf.experiments.reporting`: tables and figures beside the paper's numbers;
- :mod:`~av_clpf.experiments.bench`, :mod:`~av_clpf.experiments.fidelity`: speed, and the
  tabular model against the continuous worlds.

May import the core, both domains, the continuous worlds, the envs and the leaf modules; never
:mod:`av_clpf.supervise`, :mod:`av_clpf.commands` or :mod:`av_clpf.cli`.
"""
