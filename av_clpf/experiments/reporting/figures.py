"""Figures of a seed-aggregated study: Table I as curves, Table II as a scatter, Fig. 2 heatmaps.

Every figure is drawn on its own :class:`~matplotlib.figure.Figure` with the Agg canvas;
pyplot's global state is never touched. Inputs are the summaries of
:mod:`av_clpf.experiments.reporting.aggregate` (means and t 95% CIs over seeds).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter

from av_clpf.experiments.reporting import paper

DPI = 130
"""Resolution of every PNG [dots/inch]."""
BAND_ALPHA = 0.2
"""Opacity of the CI bands of the Table I curves."""
PANEL_INCHES = (4.2, 3.2)
"""Width and height of one panel [inches]."""


def _figure(n_cols: int, n_rows: int = 1) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(PANEL_INCHES[0] * n_cols, PANEL_INCHES[1] * n_rows), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(n_rows, n_cols, squeeze=False)


def _colours(agents: list[str]) -> dict[str, tuple]:
    cmap = colormaps["tab10"]
    return {a: cmap(i % 10) for i, a in enumerate(agents)}


def _save(fig: Figure, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


def _series(entry: dict, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.array([e["epoch"] for e in entry["epochs"]], np.float64)
    y = np.array([e.get(key, math.nan) for e in entry["epochs"]], np.float64)
    ci = np.array([c.get(key, 0.0) for c in entry.get("epochs_ci") or [{}] * len(x)], np.float64)
    return x, 100 * y, 100 * np.nan_to_num(ci)


def plot_table1(summary: dict, path: Path) -> Path | None:
    """Table I as curves: I Acc and C Acc [%] per epoch per learning agent, CI bands over seeds.

    The paper's numbers at its epochs E_i are drawn as crosses in the agent's colour (when the
    study is the paper's setting). Returns None if no agent has epochs.
    """
    agents = [a for a, e in summary["agents"].items() if e["epochs"]]
    if not agents:
        return None
    domain = summary["domain"]
    colours = _colours(list(summary["agents"]))
    fig, axes = _figure(2)
    n = len(summary.get("seeds", ()))
    for ax, (label, key, idx) in zip(axes[0], (("I Acc", "i_acc", 0), ("C Acc", "c_acc", 1)), strict=True):
        for a in agents:
            x, y, ci = _series(summary["agents"][a], key)
            ax.plot(x, y, color=colours[a], label=a, linewidth=1.4)
            if n >= 2:
                ax.fill_between(x, y - ci, y + ci, color=colours[a], alpha=BAND_ALPHA, linewidth=0)
            ref = paper.TABLE1.get(domain, {}).get(a) if summary.get("paper", True) else None
            if ref:
                pts = [
                    (e, v)
                    for e, v in zip(paper.TABLE1_EPOCHS[domain], ref[idx], strict=True)
                    if v is not None
                ]
                if pts:
                    ex, ey = zip(*pts, strict=True)
                    ax.scatter(ex, ey, color=colours[a], marker="x", s=22, linewidths=1.0)
        ax.set_xlabel("training epoch")
        ax.set_ylabel(f"{label} on {summary['train_env']} [%]")
        ax.grid(alpha=0.3)
    axes[0, 1].legend(fontsize=7, loc="lower right")
    band = f"bands: t 95% CI over {n} seeds; " if n >= 2 else ""
    fig.suptitle(f"Table I ({domain}): {band}crosses: the paper", fontsize=9)
    return _save(fig, path)


def plot_table2(summary: dict, path: Path) -> Path:
    """Table II as a scatter: violations against nominal reward per episode, one panel per env.

    Error bars are t 95% CIs over seeds (with one seed: the CI over evaluation episodes); the
    paper's [violations, reward] are crosses in the agent's colour.
    """
    domain = summary["domain"]
    envs = [summary["train_env"], *summary["test_envs"]]
    agents = list(summary["agents"])
    colours = _colours(agents)
    fig, axes = _figure(len(envs))
    for i, (ax, env) in enumerate(zip(axes[0], envs, strict=True)):
        for a in agents:
            entry = summary["agents"][a]
            m = entry["envs"][env]
            seeds_ci = entry.get("envs_ci", {}).get(env) if entry.get("n", 1) >= 2 else None
            xerr = (seeds_ci or {}).get("reward", m.get("reward_ci95", 0.0))
            yerr = (seeds_ci or {}).get("violations", m.get("violations_ci95", 0.0))
            ax.errorbar(
                m["reward"],
                m["violations"],
                xerr=xerr,
                yerr=yerr,
                fmt="o",
                color=colours[a],
                markersize=4,
                capsize=2,
                label=a,
            )
            ref = paper.TABLE2.get(domain, {}).get(a) if summary.get("paper", True) else None
            if ref and i < len(ref) and ref[i] is not None:
                ax.scatter(ref[i][1], ref[i][0], color=colours[a], marker="x", s=22, linewidths=1.0)
        ax.set_title(env, fontsize=9)
        ax.set_xlabel("nominal reward per episode")
        ax.set_ylabel("violations per episode")
        ax.grid(alpha=0.3)
    axes[0, -1].legend(fontsize=7)
    n = len(summary.get("seeds", ()))
    bars = f"t 95% CI over {n} seeds" if n >= 2 else "95% CI over episodes (one seed)"
    fig.suptitle(f"Table II ({domain}): dots: ours, bars: {bars}; crosses: the paper", fontsize=9)
    return _save(fig, path)


def plot_fig2(summary: dict, scenarios: list[str], models: dict[str, list], path: Path) -> Path | None:
    """Fig. 2 (box-pushing): true constraints beside the learned ones, per map.

    ``scenarios`` are the train and test scenarios (names or paths) in the order of the
    summary's env keys; ``models`` maps an agent to its trained ensembles (one per seed). Each
    learned column is the mean over seeds of the thresholded C-hat grid
    (:func:`gridworld.graphics.constraint_grid` with mu). Returns None for other domains.
    """
    if summary["domain"] != "box-pushing":
        return None
    from av_clpf.core.config import MU
    from av_clpf.experiments.deploying import agent_constraints
    from av_clpf.experiments.domains import load_environment
    from gridworld.graphics import constraint_grid, plot_heatmaps

    rows = []
    keys = [summary["train_env"], *summary["test_envs"]]
    for key, scenario in zip(keys, scenarios, strict=True):
        env = load_environment("box-pushing", scenario)
        cols = [("True", constraint_grid(env, env.constraints.astype(np.float64), MU))]
        for a, ensembles in models.items():
            grids = [constraint_grid(env, agent_constraints(a, e, env), MU) for e in ensembles]
            title = a if len(grids) == 1 else f"{a} ({len(grids)} seeds)"
            cols.append((title, np.mean(grids, axis=0)))
        rows.append((key, cols))
    return plot_heatmaps(rows, path)


def plot_budget(curve: dict, path: Path) -> Path | None:
    """C F1 [%] on the test envs against the interventions used in training, with E (solid) and
    without E (dashed), one panel per agent; CI bands over seeds (vertical, F1) and CI bars
    (horizontal, interventions). Returns None if no agent has two budgets."""
    agents = [a for a, s in curve["agents"].items() if any(len(v) >= 2 for v in s.values())]
    if not agents:
        return None
    fig, axes = _figure(len(agents))
    for ax, agent in zip(axes[0], agents, strict=True):
        for label, style, name in (("with_e", "-", "with E"), ("without_e", "--", "without E")):
            pts = curve["agents"][agent].get(label) or []
            if len(pts) < 2:
                continue
            x = np.array([p["interventions"] for p in pts])
            y = 100 * np.array([p["f1"] for p in pts])
            yc = 100 * np.nan_to_num([p["f1_ci"] for p in pts])
            xc = np.nan_to_num([p["interventions_ci"] for p in pts])
            line = ax.plot(x, y, style, marker="o", label=name)[0]
            band = np.clip(y - yc, 0, 100), np.clip(y + yc, 0, 100)  # F1 lies in [0, 100] %
            ax.fill_between(x, *band, color=line.get_color(), alpha=BAND_ALPHA, linewidth=0)
            ax.errorbar(x, y, xerr=xc, fmt="none", ecolor=line.get_color(), alpha=0.6)
            for p, xi, yi in zip(pts, x, y, strict=True):
                ax.annotate(
                    str(p["supervised"]), (xi, yi), textcoords="offset points", xytext=(3, -10), fontsize=7
                )
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels of a short log axis overlap
        ax.set_xlabel("interventions used in training")
        ax.set_ylabel("C F1 on the test envs [%]")
        ax.set_title(f"{curve['domain']} {agent}")
        ax.legend(fontsize=8)
    return _save(fig, path)
