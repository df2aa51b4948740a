"""Tables I-III as tidy (long-format) CSV: one row per (agent, env, metric, seed or aggregate).

The Markdown tables of :mod:`~av_clpf.experiments.reporting.tables` are for people; these CSV
files are for scripts (``pandas.read_csv``): every column holds one kind of thing and every
cell one number or one name, never a packed string such as ``"[0.79 ± 0.02, -4.2 ± 0.04]"``.

- A row with a ``seed`` is that seed's number. Its ``ci95`` is the 95% CI half-width over the
  evaluation episodes where the metric has one (Table II's ``violations`` and ``reward``),
  empty otherwise.
- A row without a ``seed`` (empty) is the aggregate over the seeds: ``value`` the mean of the
  finite per-seed values, ``ci95`` the Student-t 95% half-width over them (empty for fewer
  than two), ``n_seeds`` how many there were. A report over seeds (``av-clpf report``) writes
  both kinds; a study directory (one seed: ``reproduce DOMAIN``, ``run``) writes the seed rows.
- ``paper``: the paper's number for the same cell, in the same unit (fractions, not percents;
  Table III in percent as ours), where the paper has one and the setting is the paper's.
- ``epoch``: Table I's training epoch; empty for a metric of the trained agent on an env.

Metric names are the keys of ``summary.json`` (``i_acc``, ``c_acc``, ``violations`` ...).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping, Sequence

from av_clpf.experiments.reporting import paper
from av_clpf.experiments.reporting.aggregate import t_ci95

SeedEntries = Mapping[str, Mapping[int, dict]]
"""agent -> seed -> that seed's agent entry (``{"epochs": [...], "envs": {env: metrics}}``, a
cell's ``result`` or a one-seed summary's agent entry)."""

TABLE1_COLUMNS = ("agent", "env", "epoch", "metric", "seed", "value", "ci95", "n_seeds", "paper")
TABLE2_COLUMNS = ("agent", "env", "metric", "seed", "value", "ci95", "n_seeds", "episodes", "paper")
TABLE3_COLUMNS = ("agent", "env", "metric", "seed", "value", "ci95", "n_seeds", "paper")
HORIZON_COLUMNS = ("agent", "horizon", "seed", "value", "ci95", "n_seeds")
BUDGET_COLUMNS = ("agent", "supervised", "exploration", "metric", "seed", "value", "ci95", "n_seeds")

EPOCH_METRICS = (
    "i_acc",
    "i_auc",
    "i_auc_true",
    "c_acc",
    "c_f1",
    "c_acc_none",
    "interventions",
    "intervention_rate",
)
"""Table I's per-epoch metrics (on the training env)."""
ENV_METRICS = ("c_acc", "c_f1", "c_precision", "c_recall", "c_acc_none", "phi_rows")
"""Table I's metrics of the trained agent on each env."""
TABLE2_METRICS = ("violations", "reward", "success", "steps", "min_violations")
"""Table II's metrics per env; ``violations`` and ``reward`` carry a CI over episodes."""
EPISODE_CI = {"violations": "violations_ci95", "reward": "reward_ci95"}
PAPER_PAIR = ("violations", "reward")
"""The order of the paper's Table II pairs."""

_VALUE_COLUMNS = ("seed", "value", "ci95", "n_seeds", "episodes")
"""Columns that are not part of a row's key (what the aggregate is taken over, or its result)."""


def _number(x: object) -> float | None:
    if x is None or isinstance(x, bool) or not isinstance(x, int | float):
        return None
    return float(x)


def with_aggregates(rows: list[dict], columns: Sequence[str]) -> list[dict]:
    """``rows`` (per seed) followed by one aggregate row per key: mean and t 95% CI over seeds."""
    key_columns = [c for c in columns if c not in _VALUE_COLUMNS]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r.get(c) for c in key_columns), []).append(r)
    out = list(rows)
    for key, members in groups.items():
        mean, ci, n = t_ci95(r["value"] for r in members)
        row = dict(zip(key_columns, key, strict=True))
        row.update(value=mean, ci95=ci if n >= 2 else None, n_seeds=n)
        out.append(row)
    return out


def table1_rows(summary: dict, seeds: SeedEntries) -> list[dict]:
    """Table I per seed: every epoch's metrics on the training env, every env's C metrics."""
    domain, train = summary["domain"], summary["train_env"]
    envs = [train, *summary["test_envs"]]
    epochs_shown = paper.TABLE1_EPOCHS.get(domain, ())
    rows = []
    for agent, by_seed in seeds.items():
        ref = paper.TABLE1.get(domain, {}).get(agent) if summary.get("paper", True) else None
        for seed, entry in sorted(by_seed.items()):
            for m in entry.get("epochs") or []:
                e = int(m["epoch"])
                for metric in EPOCH_METRICS:
                    value = _number(m.get(metric))
                    if value is None:
                        continue
                    p = None
                    if ref and metric in ("i_acc", "c_acc") and e in epochs_shown:
                        p = ref[0 if metric == "i_acc" else 1][epochs_shown.index(e)]
                    rows.append(_row(agent, train, metric, seed, value, paper_value=_fraction(p), epoch=e))
            for i, env in enumerate(envs):
                for metric in ENV_METRICS:
                    value = _number(entry["envs"].get(env, {}).get(metric))
                    if value is None:
                        continue
                    p = ref[2][i - 1] if ref and metric == "c_acc" and 1 <= i <= 3 else None
                    rows.append(_row(agent, env, metric, seed, value, paper_value=_fraction(p)))
    return rows


def table2_rows(summary: dict, seeds: SeedEntries) -> list[dict]:
    """Table II per seed: violations and reward per episode (CIs over episodes), arrival."""
    domain = summary["domain"]
    envs = [summary["train_env"], *summary["test_envs"]]
    rows = []
    for agent, by_seed in seeds.items():
        ref = paper.TABLE2.get(domain, {}).get(agent) if summary.get("paper", True) else None
        for seed, entry in sorted(by_seed.items()):
            for i, env in enumerate(envs):
                m = entry["envs"].get(env, {})
                for metric in TABLE2_METRICS:
                    value = _number(m.get(metric))
                    if value is None:
                        continue
                    pair = ref[i] if ref and i < len(ref) else None
                    p = pair[PAPER_PAIR.index(metric)] if pair and metric in PAPER_PAIR else None
                    ci = _number(m.get(EPISODE_CI.get(metric, "")))
                    rows.append(
                        _row(agent, env, metric, seed, value, ci, paper_value=p, episodes=m.get("episodes"))
                    )
    return rows


def table3_rows(domain: str, t3: dict, show_paper: bool = True) -> list[dict]:
    """Table III per seed: the percent decrease in violations with E (``pct_decrease``; NaN where
    undefined) and the violations with and without E (:func:`aggregate.table3`'s ``per_seed``)."""
    rows = []
    for agent, row in t3["agents"].items():
        ref = paper.TABLE3.get(domain, {}).get(agent) if show_paper else None
        for i, env in enumerate(t3["envs"]):
            p = ref[i] if ref and i < len(ref) else None
            for seed, c in sorted(row[env]["per_seed"].items()):
                rows.append(_row(agent, env, "pct_decrease", seed, c["pct"], paper_value=p))
                rows.append(_row(agent, env, "violations_e", seed, c["v_e"]))
                rows.append(_row(agent, env, "violations_no_e", seed, c["v_no_e"]))
    return rows


def horizon_rows(seeds: SeedEntries) -> list[dict]:
    """p(h | D) after the last epoch, per agent, horizon h and seed."""
    rows = []
    for agent, by_seed in seeds.items():
        for seed, entry in sorted(by_seed.items()):
            epochs = entry.get("epochs") or []
            post = epochs[-1].get("horizon_posterior") if epochs else None
            for h, p in sorted((post or {}).items(), key=lambda kv: int(kv[0])):
                rows.append(
                    {"agent": agent, "horizon": int(h), "seed": seed, "value": float(p), "n_seeds": 1}
                )
    return rows


def budget_rows(curve: dict) -> list[dict]:
    """The budget sweep per seed: interventions used and mean test C F1, per agent, supervised
    episodes per epoch and exploration (:func:`aggregate.budget_curves`' ``per_seed``)."""
    rows = []
    for agent, series in curve["agents"].items():
        for label, explore in (("with_e", True), ("without_e", False)):
            for point in series.get(label, []):
                for seed, values in sorted(point["per_seed"].items()):
                    for metric in ("interventions", "c_f1"):
                        rows.append(
                            {
                                "agent": agent,
                                "supervised": int(point["supervised"]),
                                "exploration": explore,
                                "metric": metric,
                                "seed": seed,
                                "value": float(values[metric]),
                                "n_seeds": 1,
                            }
                        )
    return rows


WORLD_METRICS = ("violations", "c1", "c2", "reward", "success", "collisions", "at_fault")
"""Table II in the worlds: each world's metrics and its calibrated model's, per episode."""
WORLDS_COLUMNS = ("agent", "env", "world", "source", "metric", "seed", "value", "ci95", "n_seeds", "episodes")


def worlds_rows(seeds: SeedEntries) -> list[dict]:
    """Table II in the worlds per seed: ``source`` ``world`` (driven there) or ``model`` (the
    tabular model calibrated from that world); CIs over episodes."""
    rows = []
    for agent, by_seed in seeds.items():
        for seed, entry in sorted(by_seed.items()):
            for env, m in entry["envs"].items():
                for world, sides in (m.get("worlds") or {}).items():
                    for source in ("world", "model"):
                        side = sides[source]
                        for metric in WORLD_METRICS:
                            value = _number(side.get(metric))
                            if value is None:
                                continue
                            row = _row(agent, env, metric, seed, value, _number(side.get(f"{metric}_ci95")))
                            row.update(world=world, source=source, episodes=side.get("episodes"))
                            rows.append(row)
    return rows


def study_csvs(summary: dict, seeds: SeedEntries, over_seeds: bool) -> dict[str, str]:
    """The CSV text of Table I, Table II and (for learners) the horizon posterior of one study,
    by file stem; ``over_seeds`` adds the aggregate rows."""
    out = {
        "table1": table_csv(TABLE1_COLUMNS, table1_rows(summary, seeds), over_seeds),
        "table2": table_csv(TABLE2_COLUMNS, table2_rows(summary, seeds), over_seeds),
    }
    worlds = worlds_rows(seeds)
    if worlds:
        out["table2_worlds"] = table_csv(WORLDS_COLUMNS, worlds, over_seeds)
    horizons = horizon_rows(seeds)
    if horizons:
        out["horizons"] = table_csv(HORIZON_COLUMNS, horizons, over_seeds)
    return out


def table_csv(columns: Sequence[str], rows: list[dict], over_seeds: bool = True) -> str:
    """CSV text of per-seed rows, followed by their aggregates if ``over_seeds``."""
    return csv_text(columns, with_aggregates(rows, columns) if over_seeds else rows)


def _fraction(percent: float | None) -> float | None:
    return None if percent is None else percent / 100.0


def _row(
    agent: str,
    env: str,
    metric: str,
    seed: int,
    value: float,
    ci: float | None = None,
    *,
    paper_value: float | None = None,
    epoch: int | None = None,
    episodes: int | None = None,
) -> dict:
    return {
        "agent": agent,
        "env": env,
        "epoch": epoch,
        "metric": metric,
        "seed": int(seed),
        "value": float(value),
        "ci95": ci,
        "n_seeds": 1,
        "episodes": episodes,
        "paper": paper_value,
    }


def _cell(x: object) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    if isinstance(x, float):
        return repr(x)  # every digit: the CSV holds the numbers of summary.json exactly
    return str(x)


def csv_text(columns: Sequence[str], rows: Iterable[dict]) -> str:
    """The rows as CSV with a header; None and NaN are empty cells, floats keep every digit."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in columns])
    return buf.getvalue()


__all__ = [
    "BUDGET_COLUMNS",
    "HORIZON_COLUMNS",
    "TABLE1_COLUMNS",
    "TABLE2_COLUMNS",
    "TABLE3_COLUMNS",
    "WORLDS_COLUMNS",
    "SeedEntries",
    "budget_rows",
    "csv_text",
    "horizon_rows",
    "study_csvs",
    "table1_rows",
    "table_csv",
    "table2_rows",
    "table3_rows",
    "with_aggregates",
    "worlds_rows",
]
