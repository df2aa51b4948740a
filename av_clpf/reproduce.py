"""``av-clpf reproduce DOMAIN``: a domain's rows of Tables I and II (and Fig. 2 for box-pushing),
on the paper's scenarios and the arrival test scenario of :data:`ARRIVAL_TESTS`.

``av-clpf reproduce all --seeds N`` instead runs the bundled sweep ``paper.toml`` (both
domains, every agent, with and without the exploration bonus E) over seeds 0..N-1 through the
batch engine, and writes one report of Tables I-III and Fig. 2 (:func:`reproduce_all`).

OUT/summary.json            every number, machine-readable (fractions, not percents)
OUT/table1.md, table1.csv   Table I: I Acc / C Acc per epoch and on the test envs
OUT/table2.md, table2.csv   Table II: [violations, reward] per episode with 95% CIs, goal-reach
                            rate and steps, and the fewest violations possible
OUT/findings.md             the paper's claims and arrival, checked against our numbers
OUT/heatmaps.png            Fig. 2: true vs learned constraint maps (box-pushing)
OUT/runs/AGENT/             each trained agent (reused when the command is rerun)
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from av_clpf.core.agents import AGENTS
from av_clpf.core.config import DeployConfig, HumanConfig, TrainConfig
from av_clpf.domains import DEFAULTS, TRUE_HORIZON
from av_clpf.experiment import best_proactive, slug, study
from av_clpf.reporting import tables
from av_clpf.runs import atomic_write, check_writable, write_json

DEFAULT_EPOCHS = {"box-pushing": 10, "av": 20}
"""Training epochs as in Table I."""
PAPER_SWEEP = "paper"
"""The bundled sweep behind ``reproduce all``: ``scenarios/sweeps/paper.toml``."""
ARRIVAL_TESTS = {"box-pushing": ("unavoidable",), "av": ("bottleneck",)}
"""Test scenarios evaluated after the paper's (issue 10): some goals are only reachable across
constraints (a rug band), or through one bottleneck (two all-way stops)."""
ARRIVAL_RATE = 0.95
"""Goal-reach rate below which the findings say an agent fails to arrive [episodes]."""
STEPS_RATIO = 1.5
"""Steps per episode, as a multiple of the oracle's, above which the findings flag the oracle or
a proactive agent (reactive may detour around the constraints it hallucinates)."""
MIN_VIOLATIONS_SLACK = 0.10
"""Relative excess over the fewest violations possible that the findings accept for the oracle
and the best proactive agent, on envs where some violation is unavoidable."""


def findings(summary: dict) -> list[tuple[str, bool]]:
    """The paper's findings per test env, then arrival on every env (:func:`arrival_findings`), as
    (statement, holds) pairs computed from our numbers."""
    best = best_proactive(summary)
    agents = summary["agents"]
    out: list[tuple[str, bool]] = []
    if best is None or "reactive" not in agents:
        return out + arrival_findings(summary)
    for t in summary["test_envs"]:
        b, r = agents[best]["envs"][t], agents["reactive"]["envs"][t]
        out.append((f"{t}: best proactive {best} C Acc {b['c_acc']:.3f} >= 0.97", b["c_acc"] >= 0.97))
        out.append(
            (
                f"{t}: C Acc {b['c_acc']:.3f} >= reactive {r['c_acc']:.3f} + 0.05",
                b["c_acc"] >= r["c_acc"] + 0.05,
            )
        )
        if "ignorant" in agents:
            i = agents["ignorant"]["envs"][t]
            out.append(
                (
                    f"{t}: violations {best} {b['violations']:.3f} < reactive {r['violations']:.3f} "
                    f"< ignorant {i['violations']:.3f}",
                    b["violations"] < r["violations"] < i["violations"],
                )
            )
        if "oracle" in agents:
            o = agents["oracle"]["envs"][t]["reward"]
            for a, entry in agents.items():
                if a in ("ignorant", "oracle", "reactive"):
                    continue
                rw = entry["envs"][t]["reward"]
                out.append(
                    (f"{t}: {a} reward {rw:.2f} within 10% of oracle {o:.2f}", abs(rw - o) <= 0.1 * abs(o))
                )
    return out + arrival_findings(summary)


def arrival_findings(summary: dict) -> list[tuple[str, bool]]:
    """Arrival on every env (issue 10): the agents that reach the goal in fewer than
    :data:`ARRIVAL_RATE` of the episodes, the oracle and proactive agents that take more than
    :data:`STEPS_RATIO` x the oracle's steps, and, where some violation is unavoidable, the
    oracle's and the best proactive agent's violations against the fewest possible."""
    agents = summary["agents"]
    best = best_proactive(summary)
    out: list[tuple[str, bool]] = []
    for t in [summary["train_env"], *summary["test_envs"]]:
        env = {a: e["envs"][t] for a, e in agents.items()}
        late = [(a, m["success"]) for a, m in env.items() if not m["success"] >= ARRIVAL_RATE]
        out += [
            (f"{t}: {a} reaches the goal in {r:.1%} of episodes (< {ARRIVAL_RATE:.0%})", False)
            for a, r in late
        ]
        if not late:
            low = min(m["success"] for m in env.values())
            out.append(
                (
                    f"{t}: every agent reaches the goal in >= {ARRIVAL_RATE:.0%} of episodes "
                    f"({low:.1%} lowest)",
                    True,
                )
            )
        if "oracle" not in env:
            continue
        o = env["oracle"]
        ratios = {a: m["steps"] / o["steps"] for a, m in env.items() if a not in ("ignorant", "reactive")}
        slow = [(a, x) for a, x in ratios.items() if not x <= STEPS_RATIO]
        out += [(f"{t}: {a} takes {x:.2f} x the oracle's steps (> {STEPS_RATIO:g})", False) for a, x in slow]
        if not slow:
            top = max(ratios.values())
            out.append(
                (
                    f"{t}: the oracle and proactive agents take <= {STEPS_RATIO:g} x the oracle's steps "
                    f"({top:.2f} most)",
                    True,
                )
            )
        least = o.get("min_violations", 0.0)
        if least > 0:
            for a in dict.fromkeys(x for x in ("oracle", best) if x):
                v = env[a]["violations"]
                ok = v <= (1.0 + MIN_VIOLATIONS_SLACK) * least
                out.append(
                    (
                        f"{t}: {a} violations {v:.3f} within {MIN_VIOLATIONS_SLACK:.0%} of the fewest "
                        f"possible {least:.3f}",
                        ok,
                    )
                )
    return out


def heatmaps(summary: dict, out: Path) -> Path | None:
    """Fig. 2: true constraints and the learned ones of ``reactive`` and the best proactive agent."""
    from av_clpf.domains import load_environment
    from av_clpf.experiment import agent_constraints
    from av_clpf.runs import load_run
    from gridworld.graphics import constraint_grid, plot_heatmaps

    best = best_proactive(summary)
    shown = [a for a in ("reactive", best) if a and (out / "runs" / slug(a)).is_dir()]
    models = {a: load_run(out / "runs" / slug(a))[1] for a in shown}
    mu = DeployConfig().threshold
    rows = []
    for name in [summary["train_env"], *summary["test_envs"]]:
        env = load_environment("box-pushing", name)
        cols = [("True", constraint_grid(env, env.constraints.astype(np.float64), mu))]
        for a in shown:
            cols.append((a, constraint_grid(env, agent_constraints(a, models[a], env), mu)))
        rows.append((name, cols))
    return plot_heatmaps(rows, out / "heatmaps.png")


def reproduce(
    domain: str,
    out: Path,
    *,
    seed: int = 0,
    episodes: int = 10_000,
    epochs: int | None = None,
    workers: int | None = None,
    agents: list[str] | None = None,
) -> dict:
    """Train all agents of ``domain`` on its training scenario and score them everywhere."""
    out = check_writable(out)
    t0 = time.perf_counter()
    human = HumanConfig(horizon=f"H={TRUE_HORIZON[domain]}")
    cfg = TrainConfig(epochs=DEFAULT_EPOCHS[domain] if epochs is None else epochs)
    summary = study(
        domain,
        DEFAULTS[domain]["train"],
        (*DEFAULTS[domain]["tests"], *ARRIVAL_TESTS[domain]),
        agents or list(AGENTS[domain]),
        out,
        seed=seed,
        episodes=episodes,
        human=human,
        train_config=cfg,
        deploy=DeployConfig(),
        workers=workers,
    )
    summary["seconds"] = time.perf_counter() - t0
    write_outputs(summary, out)
    return summary


def write_outputs(summary: dict, out: Path) -> None:
    """summary.json, Tables I and II (Markdown and CSV), findings.md, and Fig. 2 for box-pushing."""
    checks = findings(summary)
    summary["findings"] = [{"claim": c, "holds": ok} for c, ok in checks]
    write_json(out / "summary.json", summary)
    for n, (md, rows) in {
        "table1": (tables.table1_markdown, tables.table1_rows),
        "table2": (tables.table2_markdown, tables.table2_rows),
    }.items():
        atomic_write(out / f"{n}.md", md(summary))
        atomic_write(out / f"{n}.csv", tables.csv_text(*rows(summary)))
    lines = [f"# Findings ({summary['domain']})", ""] + [f"- [{'x' if ok else ' '}] {c}" for c, ok in checks]
    atomic_write(out / "findings.md", "\n".join(lines) + "\n")
    written = ["summary.json", "table1.md", "table2.md", "findings.md"]
    if summary["domain"] == "box-pushing":
        heatmaps(summary, out)
        written.append("heatmaps.png")
    print(tables.table1_markdown(summary))
    print(tables.table2_markdown(summary))
    print("\n".join(lines))
    took = f" in {summary['seconds']:.0f} s" if "seconds" in summary else ""
    print(f"\nwrote {', '.join(written)} to {out}{took}")


def paper_sweep_path() -> Path:
    """``scenarios/sweeps/paper.toml``, found like every bundled scenario (never via the cwd)."""
    from av_clpf.errors import InputError
    from av_clpf.scenarios import scenarios_root

    path = scenarios_root() / "sweeps" / f"{PAPER_SWEEP}.toml"
    if not path.is_file():
        raise InputError(f"{path}: the bundled sweep of the paper's experiments is missing")
    return path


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
    ``out`` (resumable: finished cells are kept), then :func:`~av_clpf.reporting.report.write_report`.

    Returns:
        The path of ``out/report/README.md``.
    """
    from dataclasses import replace

    from av_clpf.batch import load_sweep, run_batch
    from av_clpf.errors import InputError
    from av_clpf.reporting.report import write_report

    if seeds < 1:
        raise InputError(f"--seeds must be >= 1, got {seeds}")
    out = check_writable(out)
    t0 = time.perf_counter()
    path = paper_sweep_path()
    sweep = replace(load_sweep(path), seeds=tuple(range(seeds)))
    result = run_batch(sweep, out, executor=executor, workers=workers, address=address)
    readme = write_report(out)
    took = time.perf_counter() - t0
    print(
        f"reproduce all: {result.total} cells ({result.done} run, {result.skipped} reused, "
        f"{result.failed} failed) over {seeds} seed(s) in {took:.0f} s; report: {readme}"
    )
    return readme
