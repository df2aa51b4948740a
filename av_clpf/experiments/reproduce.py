"""``av-clpf reproduce DOMAIN``: a domain's rows of Tables I and II (and Fig. 2 for box-pushing),
on the paper's scenarios and the domain's arrival test scenarios (``DomainSpec.arrival_tests``).

``av-clpf reproduce all --seeds N`` instead runs the bundled sweep ``paper.toml`` (both
domains, every agent, with and without the exploration bonus E) over seeds 0..N-1 through the
batch engine, and writes one report of Tables I-III and Fig. 2 (:func:`reproduce_all`).

OUT/summary.json            every number, machine-readable (fractions, not percents)
OUT/table1.md, table1.csv   Table I: I Acc / C Acc per epoch and on the test envs (every CSV
                            tidy: one row per agent, env, metric and seed, :mod:`.reporting.tidy`)
OUT/table2.md, table2.csv   Table II: [violations, reward] per episode with 95% CIs, goal-reach
                            rate and steps, and the fewest violations possible
OUT/table2_worlds.md, .csv  with --worlds (AV): Table II as driven in highway-env and SUMO, each
                            beside the model calibrated from it
OUT/fidelity.md             with --worlds: each calibrated model against its world, c1 and c2 apart
OUT/horizons.md, .csv       the learners' posterior over the human's horizon
OUT/findings.md             the paper's claims and arrival, checked against our numbers
OUT/heatmaps.png            Fig. 2: true vs learned constraint maps (box-pushing)
OUT/runs/AGENT/             each trained agent (reused when the command is rerun)
"""

from __future__ import annotations

import importlib
import threading
import time
from pathlib import Path

from av_clpf.core.config import DeployConfig, TrainConfig
from av_clpf.experiments.batch.cells import WORLD_EPISODES
from av_clpf.experiments.domains import EVAL_EPISODES, spec
from av_clpf.experiments.reporting import tables, tidy
from av_clpf.experiments.reporting.findings import best_proactive, findings
from av_clpf.experiments.study import slug, study
from av_clpf.files import atomic_write, hold_directory, write_json
from av_clpf.scenarios import resolve_sweep

PAPER_SWEEP = "paper"
"""The bundled sweep behind ``reproduce all``: ``scenarios/sweeps/paper.toml``."""


def heatmaps(summary: dict, out: Path) -> Path | None:
    """Fig. 2: true constraints and the learned ones of ``reactive`` and the best proactive agent."""
    from av_clpf.experiments.reporting import figures
    from av_clpf.experiments.runs import load_run

    best = best_proactive(summary)
    shown = [a for a in ("reactive", best) if a and (out / "runs" / slug(a)).is_dir()]
    models = {a: [load_run(out / "runs" / slug(a))[1]] for a in shown}
    scenarios = [summary["train_env"], *summary["test_envs"]]
    return figures.plot_fig2(summary, scenarios, models, out / "heatmaps.png")


def reproduce(
    domain: str,
    out: Path,
    *,
    seed: int = 0,
    episodes: int = EVAL_EPISODES,
    epochs: int | None = None,
    workers: int | None = None,
    agents: list[str] | None = None,
    worlds: tuple[str, ...] = (),
    world_episodes: int = WORLD_EPISODES,
) -> dict:
    """Train all agents of ``domain`` on its training scenario and score them everywhere (AV, with
    ``worlds``: also Table II as driven in those worlds, ``world_episodes`` per agent and env).

    Raises:
        InputError: Bad settings, or ``out`` in use by another process (named in the message).
    """
    t0 = time.perf_counter()
    d = spec(domain)
    cfg = TrainConfig(epochs=d.epochs if epochs is None else epochs)
    with hold_directory(out) as out:
        summary = study(
            domain,
            d.train,
            (*d.tests, *d.arrival_tests),
            agents or list(d.agents),
            out,
            seed=seed,
            episodes=episodes,
            human=d.human(),
            train_config=cfg,
            deploy=DeployConfig(),
            workers=workers,
            worlds=worlds if domain == "av" else (),
            world_episodes=world_episodes,
            on_idle=_import_figures if domain == "box-pushing" else None,
        )
        summary["seconds"] = time.perf_counter() - t0
        write_outputs(summary, out)
    return summary


def _import_figures() -> None:
    """Import matplotlib and the figures' module on a thread while the last cells run on a
    core that would otherwise be idle (1.0-1.4 s that Fig. 2 paid at the end)."""

    def target() -> None:
        importlib.import_module("av_clpf.experiments.reporting.figures")
        importlib.import_module("gridworld.graphics")

    threading.Thread(target=target, daemon=True, name="av-clpf-import-figures").start()


def write_outputs(summary: dict, out: Path) -> None:
    """summary.json, Tables I and II and the horizon posterior (Markdown and CSV), findings.md, and
    Fig. 2 for box-pushing."""
    checks = findings(summary)
    summary["findings"] = [{"claim": c, "holds": ok} for c, ok in checks]
    write_json(out / "summary.json", summary)
    seeds = {agent: {int(summary["seed"]): entry} for agent, entry in summary["agents"].items()}
    csvs = tidy.study_csvs(summary, seeds, over_seeds=False)
    written = ["summary.json"]

    def write(name: str, text: str) -> None:
        atomic_write(out / name, text)
        written.append(name)

    for n, md in {
        "table1": tables.table1_markdown,
        "table2": tables.table2_markdown,
        "horizons": tables.horizon_markdown,
    }.items():
        write(f"{n}.md", md(summary))
        if n in csvs:
            write(f"{n}.csv", csvs[n])
    if tables.table_worlds(summary):
        write("table2_worlds.md", tables.worlds_markdown(summary))
        write("table2_worlds.csv", csvs["table2_worlds"])
        write("fidelity.md", tables.fidelity_markdown(summary))
    lines = [f"# Findings ({summary['domain']})", ""] + [f"- [{'x' if ok else ' '}] {c}" for c, ok in checks]
    write("findings.md", "\n".join(lines) + "\n")
    if summary["domain"] == "box-pushing":
        heatmaps(summary, out)
        written.append("heatmaps.png")
    print(tables.table1_markdown(summary))
    print(tables.table2_markdown(summary))
    print(tables.horizon_markdown(summary))
    if tables.table_worlds(summary):
        print(tables.worlds_markdown(summary))
        print(tables.fidelity_markdown(summary))
    print("\n".join(lines))
    took = f" in {summary['seconds']:.0f} s" if "seconds" in summary else ""
    print(f"\nwrote {', '.join(written)} to {out}{took}")


def reproduce_all(
    out: Path,
    *,
    seeds: int = 1,
    executor: str = "local",
    workers: int | None = None,
    address: str | None = None,
) -> Path:
    """Tables I-III and Fig. 2 for both domains over seeds 0..``seeds``-1, and one report.

    Runs the bundled ``paper.toml`` sweep with its seeds replaced by ``range(seeds)`` into
    ``out`` (resumable: finished cells are kept), then
    :func:`~av_clpf.experiments.reporting.report.write_report`.

    Returns:
        The path of ``out/report/README.md``.
    """
    from dataclasses import replace

    from av_clpf.errors import InputError
    from av_clpf.experiments.batch import load_sweep, run_batch
    from av_clpf.experiments.reporting.report import write_report

    if seeds < 1:
        raise InputError(f"--seeds must be >= 1, got {seeds}")
    t0 = time.perf_counter()
    sweep = replace(load_sweep(resolve_sweep(PAPER_SWEEP)), seeds=tuple(range(seeds)))
    with hold_directory(out) as out:  # the report too: no other batch may add cells meanwhile
        result = run_batch(sweep, out, executor=executor, workers=workers, address=address)
        readme = write_report(out)
    took = time.perf_counter() - t0
    print(
        f"reproduce all: {result.total} cells ({result.done} run, {result.skipped} reused, "
        f"{result.failed} failed) over {seeds} seed(s) in {took:.0f} s; report: {readme}"
    )
    return readme
