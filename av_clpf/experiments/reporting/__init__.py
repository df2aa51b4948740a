"""Tables and figures: our results beside the paper's.

:mod:`~av_clpf.experiments.reporting.paper` (the published numbers), ``tables`` (Markdown and
CSV), ``figures`` (matplotlib, Agg only), ``findings`` (the paper's claims checked),
``aggregate`` (a batch directory over seeds) and ``report`` (``av-clpf report DIR``).

May import the core, the domain registry, :mod:`~av_clpf.experiments.study`,
:mod:`~av_clpf.experiments.runs` and the leaf modules; it reads batch directories as files and
never imports :mod:`~av_clpf.experiments.batch` or :mod:`~av_clpf.experiments.reproduce`.
"""
