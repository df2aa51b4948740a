"""Arguments and settings that several verbs share (``--human-*``, ``--epochs``, scenarios)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def nonnegative(kind: type) -> Any:
    """An argparse type: a number of ``kind`` that is >= 0."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
        return value

    return parse


def per_domain(field: str, domain: str | None = None) -> str:
    """``10 box-pushing, 20 av``: a registry field of every domain (or of ``domain`` only: ``20``),
    for help texts."""
    from av_clpf.experiments.domains import DOMAINS

    if domain is not None:
        return str(getattr(DOMAINS[domain], field))
    return ", ".join(f"{getattr(d, field)} {name}" for name, d in DOMAINS.items())


def add_episodes(
    p: argparse.ArgumentParser, what: str, flag: str = "--episodes", default: int | None = None
) -> None:
    """An episode count, by default Table II's (:data:`~av_clpf.experiments.domains.EVAL_EPISODES`)."""
    if default is None:
        from av_clpf.experiments.domains import EVAL_EPISODES

        default = EVAL_EPISODES
    p.add_argument(flag, type=nonnegative(int), default=default, help=f"{what} (default {default})")


def add_run(p: argparse.ArgumentParser, av_only: bool = False) -> None:
    """``RUN_DIR`` and ``--scenario`` (default: the run's own) of the verbs that deploy a run."""
    what = "AV run directory" if av_only else "run directory"
    p.add_argument("run_dir", help=f"{what} (av-clpf train, or runs/<id> of a batch)")
    kind = "bundled AV name" if av_only else "bundled name"
    p.add_argument("--scenario", default=None, help=f"{kind} or file (default: the run's own)")


def add_seed(
    p: argparse.ArgumentParser, what: str = "seed of training and evaluation", default: int | None = 0
) -> None:
    """``--seed``: by default 0, or (``default=None``) the run's own seed."""
    shown = "the run's" if default is None else default
    p.add_argument("--seed", type=int, default=default, help=f"{what} (default {shown})")


def add_domain(p: argparse.ArgumentParser) -> None:
    """``--domain``: one of the bundled domains, the first by default."""
    from av_clpf.scenarios import DOMAINS

    p.add_argument("--domain", choices=DOMAINS, default=DOMAINS[0], help=f"domain (default {DOMAINS[0]})")


def add_epochs(p: argparse.ArgumentParser, domain: str | None = None) -> None:
    """``--epochs``: by default the domain's (``domain``: a verb of one domain only)."""
    p.add_argument(
        "--epochs", type=int, default=None, help=f"training epochs (default {per_domain('epochs', domain)})"
    )


def add_human(p: argparse.ArgumentParser, domain: str | None = None) -> None:
    """``--human-eps``, ``--human-horizon``, ``--human-beta``: the simulated human (eqs. 3-5)
    (``domain``: a verb of one domain only shows that domain's default horizon)."""
    from av_clpf.core.config import HumanConfig

    base = HumanConfig()
    g = p.add_argument_group("simulated human H = <eps, h, beta> (eqs. 3-5)")
    g.add_argument(
        "--human-eps", type=float, default=None, help=f"observer noise eps in (0, 1] (default {base.eps})"
    )
    g.add_argument(
        "--human-horizon",
        default=None,
        help="true horizon h, or a prior string such as U(2,4) "
        f"(default {per_domain('true_horizon', domain)})",
    )
    g.add_argument(
        "--human-beta",
        type=float,
        default=None,
        help=f"intervention temperature beta (default {', '.join(map(str, base.beta))})",
    )


def human(args: argparse.Namespace, domain: str):
    """The :class:`~av_clpf.core.config.HumanConfig` of ``--human-*`` (the paper's by default)."""
    from av_clpf.core.config import HumanConfig
    from av_clpf.core.priors import parse_prior
    from av_clpf.experiments.domains import spec

    paper = spec(domain).human()
    prior = parse_prior(args.human_horizon if args.human_horizon is not None else paper.horizon)
    return HumanConfig(
        eps=paper.eps if args.human_eps is None else args.human_eps,
        horizon=f"H={prior.text}" if prior.text.isdigit() else prior.text,
        beta=paper.beta if args.human_beta is None else (args.human_beta,),
    )


def train_config(args: argparse.Namespace, domain: str):
    """The :class:`~av_clpf.core.config.TrainConfig` of ``--epochs`` (the domain's by default)."""
    from av_clpf.core.config import TrainConfig
    from av_clpf.experiments.domains import spec

    return TrainConfig(epochs=spec(domain).epochs if args.epochs is None else args.epochs)


def portable(domain: str, scenario: str) -> str:
    """Bundled names stay names; files become absolute paths, so a run can be evaluated anywhere."""
    from av_clpf.scenarios import looks_like_path, resolve

    path = resolve(domain, scenario)
    return str(path.resolve()) if looks_like_path(scenario) else scenario


def output_file(path: str | None) -> Path | None:
    """A ``--json`` path checked before any work starts (None if not given)."""
    from av_clpf.files import check_output_file

    return None if path is None else check_output_file(Path(path))


def write_output(path: Path | None, obj: Any) -> None:
    """Write ``obj`` to a ``--json`` path, if one was given."""
    from av_clpf.files import write_json

    if path is not None:
        write_json(path, obj)
