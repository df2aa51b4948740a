"""Aggregate a batch directory's cells over seeds: mean and 95% CI (Tables I-III).

A batch directory (written by ``av-clpf batch``) holds ``sweep.json`` and one
``cells/<id>.json`` per (domain, train/test envs, agent, human, exploration, seed). Cells that
differ only in ``seed`` (and ``exploration``) form one *study*; per study this module builds,
for each exploration setting, a summary shaped like :func:`av_clpf.experiments.study.study`'s
``summary.json`` whose numbers are means over seeds, with the per-seed spread beside them:

    {"domain", "train_env", "test_envs", "episodes", "epochs", "human", "exploration",
     "seeds": [...], "paper": bool,
     "agents": {agent: {"n": seeds, "seeds": [...], "runs": {seed: run id},
                        "epochs": [mean per epoch], "epochs_ci": [CI per epoch],
                        "envs": {env: mean}, "envs_ci": {env: CI}}}}

The CI is Student's t: half-width t_{0.975, n-1} s / sqrt(n) over the n per-seed values
(0 when n = 1; then tables fall back to the within-seed CI over evaluation episodes).
Table III's percent decrease in violations with E versus without is paired by seed.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.special import stdtrit

from av_clpf.core.agents import BASELINES
from av_clpf.errors import InputError
from av_clpf.experiments.domains import DOMAINS

FORMAT = 1
"""The batch directory format this module reads (``sweep.json`` and cell files)."""
CONFIDENCE = 0.95
"""Two-sided confidence level of every interval over seeds."""


def t_ci95(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean, Student-t half-width (level :data:`CONFIDENCE`) and count of the finite values.

    NaN values (e.g. an AUC on data without interventions) are left out. The half-width is 0
    for a single value and NaN for none.
    """
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], np.float64)
    n = len(x)
    if n == 0:
        return float("nan"), float("nan"), 0
    if n == 1:
        return float(x[0]), 0.0, 1
    q = float(stdtrit(n - 1, 0.5 + CONFIDENCE / 2))  # Student's t quantile
    return float(x.mean()), float(q * x.std(ddof=1) / math.sqrt(n)), n


def _numeric(d: dict) -> dict[str, float]:
    return {k: float(v) for k, v in d.items() if isinstance(v, int | float) and not isinstance(v, bool)}


def mean_dicts(dicts: Sequence[dict]) -> tuple[dict[str, float], dict[str, float]]:
    """Per-key mean and t 95% CI half-width of the numeric values of several dicts."""
    keys: list[str] = []
    for d in dicts:
        keys += [k for k in _numeric(d) if k not in keys]
    mean, ci = {}, {}
    for k in keys:
        m, h, _ = t_ci95(_numeric(d).get(k, float("nan")) for d in dicts)
        mean[k], ci[k] = m, h
    return mean, ci


# -- reading a batch directory -----------------------------------------------------------------


@dataclass(frozen=True)
class BatchCells:
    """The cells of one batch directory, split by outcome."""

    sweep: dict
    """``sweep.json`` as written by the batch engine."""
    ok: list[dict] = field(default_factory=list)
    """Cells with ``status == "ok"`` and a result."""
    failed: list[dict] = field(default_factory=list)
    """Cells that ran and failed (their ``error`` says why)."""
    missing: list[str] = field(default_factory=list)
    """Ids listed in ``sweep.json`` without a cell file (not run yet, or interrupted)."""


def read_cells(out: Path) -> BatchCells:
    """Read ``OUT/sweep.json`` and ``OUT/cells/*.json``; InputError if OUT is not a batch dir."""
    out = Path(out)
    if not out.is_dir():
        raise InputError(f"{out}: no such directory")
    sweep_file = out / "sweep.json"
    if not sweep_file.is_file():
        raise InputError(f"{out}: not a batch directory (no sweep.json; write one with av-clpf batch)")
    try:
        sweep = json.loads(sweep_file.read_text())
    except ValueError as err:
        raise InputError(f"{sweep_file}: not JSON ({err})") from None
    found = sweep.get("format") if isinstance(sweep, dict) else None
    if found != FORMAT:
        raise InputError(f"{sweep_file}: unsupported batch format {found!r} (expected {FORMAT})")
    listed = [str(i) for i in sweep.get("cells", [])]
    files = sorted((out / "cells").glob("*.json")) if (out / "cells").is_dir() else []
    by_id: dict[str, dict] = {}
    for f in files:
        try:
            cell = json.loads(f.read_text())
        except ValueError as err:
            raise InputError(f"{f}: not JSON ({err})") from None
        if not isinstance(cell, dict) or "key" not in cell or "status" not in cell:
            raise InputError(f"{f}: not a batch cell (no key or status)")
        by_id[str(cell.get("id", f.stem))] = cell
    ids = listed or sorted(by_id)
    if not ids:
        raise InputError(f"{out}: no cells (sweep.json lists none and cells/ is empty)")
    result = BatchCells(sweep)
    for i in ids:
        cell = by_id.get(i)
        if cell is None:
            result.missing.append(i)
        elif cell["status"] == "ok" and cell.get("result"):
            result.ok.append(cell)
        else:
            result.failed.append(cell)
    if not result.ok and not result.failed:
        raise InputError(f"{out}: none of the {len(ids)} cells has run yet")
    return result


# -- grouping -----------------------------------------------------------------------------------


def study_key(key: dict) -> str:
    """What makes cells one study: everything in the cell key but agent, seed and exploration."""
    rest = {k: v for k, v in key.items() if k not in ("agent", "seed", "exploration")}
    return json.dumps(rest, sort_keys=True)


def is_paper_setting(key: dict) -> bool:
    """The paper's numbers apply: bundled train/test scenarios (further test scenarios may follow
    the paper's, as the arrival tests of ``paper.toml`` do) and the paper's human."""
    d = DOMAINS.get(key["domain"])
    if d is None:
        return False
    human, paper = key.get("human", {}), d.human()
    return (
        key.get("train") == d.train
        and tuple(key.get("tests", ()))[: len(d.tests)] == d.tests
        and str(human.get("horizon")) in (d.horizon, str(d.true_horizon))
        and float(human.get("eps", paper.eps)) == paper.eps
        and [float(b) for b in human.get("beta", paper.beta)] == list(paper.beta)
    )


def _agent_entry(cells: list[dict]) -> dict:
    cells = sorted(cells, key=lambda c: c["key"]["seed"])
    seeds = [int(c["key"]["seed"]) for c in cells]
    epochs_by_seed = [c["result"].get("epochs") or [] for c in cells]
    n_epochs = min((len(e) for e in epochs_by_seed), default=0)
    epochs, epochs_ci = [], []
    for i in range(n_epochs):
        m, h = mean_dicts([e[i] for e in epochs_by_seed])
        epochs.append({**m, "epoch": int(epochs_by_seed[0][i]["epoch"])})
        epochs_ci.append(h)
    env_names = list(cells[0]["result"]["envs"])
    envs, envs_ci = {}, {}
    for env in env_names:
        m, h = mean_dicts([c["result"]["envs"][env] for c in cells if env in c["result"]["envs"]])
        envs[env], envs_ci[env] = m, h
        worlds = [c["result"]["envs"][env].get("worlds") for c in cells if env in c["result"]["envs"]]
        if worlds and all(worlds):  # Table II in the worlds: each world and its model, over seeds
            envs[env]["worlds"], envs_ci[env]["worlds"] = {}, {}
            for w in worlds[0]:
                for side in ("world", "model"):
                    m, h = mean_dicts([x[w][side] for x in worlds if w in x])
                    envs[env]["worlds"].setdefault(w, {})[side] = m
                    envs_ci[env]["worlds"].setdefault(w, {})[side] = h
    posts = [e[-1].get("horizon_posterior") for e in epochs_by_seed if e and e[-1].get("horizon_posterior")]
    posterior = {
        h: float(np.mean([p.get(h, 0.0) for p in posts])) for h in sorted({h for p in posts for h in p})
    }
    return {
        "n": len(cells),
        "seeds": seeds,
        "runs": {str(s): c["id"] for s, c in zip(seeds, cells, strict=True)},
        **({"horizon_posterior": posterior} if posts else {}),
        "epochs": epochs,
        "epochs_ci": epochs_ci,
        "envs": envs,
        "envs_ci": envs_ci,
        "seconds": float(sum(c.get("seconds") or 0.0 for c in cells)),
    }


@dataclass(frozen=True)
class Study:
    """All cells that share domain, envs, human and budgets: one set of Tables I-III."""

    name: str
    """A file-system-safe name, unique within the report (the domain, suffixed if needed)."""
    key: dict
    """The shared part of the cell keys (domain, train, tests, env_keys, human, budgets)."""
    summaries: dict[bool, dict]
    """Exploration on/off -> the seed-aggregated summary (see the module docstring)."""
    cells: dict[tuple[str, bool], dict[int, dict]]
    """(agent, exploration) -> seed -> the raw cell, for pairing and for loading models."""


def _agent_order(domain: str, agents: Iterable[str]) -> list[str]:
    known = list(DOMAINS[domain].agents) if domain in DOMAINS else []
    agents = list(dict.fromkeys(agents))
    return [a for a in known if a in agents] + sorted(a for a in agents if a not in known)


def group_studies(cells: Sequence[dict]) -> list[Study]:
    """Group successful cells into studies and aggregate each over seeds."""
    groups: dict[str, list[dict]] = {}
    for c in cells:
        groups.setdefault(study_key(c["key"]), []).append(c)
    studies: list[Study] = []
    used: dict[str, int] = {}
    domain_order = {"box-pushing": 0, "av": 1}
    for sk in sorted(groups, key=lambda k: (domain_order.get(json.loads(k)["domain"], 9), k)):
        members = groups[sk]
        key = json.loads(sk)
        domain = key["domain"]
        env_keys = list(key.get("env_keys") or [key["train"], *key.get("tests", [])])
        by: dict[tuple[str, bool], dict[int, dict]] = {}
        for c in members:
            k = c["key"]
            by.setdefault((k["agent"], bool(k.get("exploration", True))), {})[int(k["seed"])] = c
        summaries = {}
        for explore in (True, False):
            agents = _agent_order(domain, [a for (a, e) in by if e == explore])
            if not agents:
                continue
            seeds = sorted({s for (a, e), d in by.items() if e == explore for s in d})
            summaries[explore] = {
                "domain": domain,
                "train_env": env_keys[0],
                "test_envs": env_keys[1:],
                "episodes": key.get("episodes"),
                "epochs": key.get("epochs"),
                "human": key.get("human"),
                "exploration": explore,
                "seeds": seeds,
                "paper": is_paper_setting(key),
                "agents": {a: _agent_entry(list(by[(a, explore)].values())) for a in agents},
            }
        used[domain] = used.get(domain, 0) + 1
        name = domain if used[domain] == 1 else f"{domain}-{used[domain]}"
        studies.append(Study(name, key, summaries, by))
    return studies


# -- paired effects ----------------------------------------------------------------------------


def paired_difference(a: Sequence[float], b: Sequence[float]) -> dict:
    """The paired difference a - b over seeds (same seed, same evaluation episodes, one setting
    changed): mean, t 95% CI half-width, count, and ``separated`` when the CI excludes 0."""
    d = [float(x) - float(y) for x, y in zip(a, b, strict=True)]
    m, h, n = t_ci95(d)
    return {"mean": m, "ci": h, "n": n, "separated": bool(n >= 2 and math.isfinite(h) and abs(m) > h)}


# -- Table III ----------------------------------------------------------------------------------


def percent_decrease(v_no_e: float, v_e: float) -> float:
    """100 (v_noE - v_E) / v_noE (Table III); 0 if both are 0, NaN (undefined) if only v_noE is."""
    if v_no_e == 0:
        return 0.0 if v_e == 0 else float("nan")
    return 100.0 * (v_no_e - v_e) / v_no_e


def table3(study: Study) -> dict:
    """Table III: percent decrease in mean violations per episode with E versus without.

    Per agent that has both exploration settings, per env: the per-seed percent decrease
    (paired by seed: both runs see the same evaluation episodes), its mean and t 95% CI over
    the seeds where it is defined, the seed-mean violations with and without E, and E's effect as
    a paired difference (:func:`paired_difference` of v_noE - v_E per seed, defined on every
    seed: > 0 where E lowers violations).

    Returns:
        ``{"envs": [...], "agents": {agent: {env: {"pct", "ci", "n", "undefined", "diff",
        "diff_ci", "separated", "v_e", "v_no_e", "per_seed": {seed: {"pct", "v_e", "v_no_e"}}}}}}``.
    """
    s = study.summaries.get(True) or next(iter(study.summaries.values()))
    envs = [s["train_env"], *s["test_envs"]]
    agents = _agent_order(s["domain"], [a for (a, e) in study.cells if not e and (a, True) in study.cells])
    out: dict = {"envs": envs, "agents": {}}
    for a in agents:
        with_e, without = study.cells[(a, True)], study.cells[(a, False)]
        seeds = sorted(set(with_e) & set(without))
        row = {}
        for env in envs:
            ve = [with_e[sd]["result"]["envs"][env]["violations"] for sd in seeds]
            vn = [without[sd]["result"]["envs"][env]["violations"] for sd in seeds]
            pcts = [percent_decrease(n, e) for n, e in zip(vn, ve, strict=True)]
            m, h, n = t_ci95(pcts)
            diff = paired_difference(vn, ve)
            row[env] = {
                "pct": m,
                "ci": h,
                "n": n,
                "undefined": len(pcts) - n,
                "diff": diff["mean"],
                "diff_ci": diff["ci"],
                "separated": diff["separated"],
                "v_e": float(np.mean(ve)) if ve else float("nan"),
                "v_no_e": float(np.mean(vn)) if vn else float("nan"),
                "per_seed": {
                    sd: {"pct": pct, "v_e": float(e), "v_no_e": float(v)}
                    for sd, pct, e, v in zip(seeds, pcts, ve, vn, strict=True)
                },
            }
        out["agents"][a] = row
    return out


# -- the feedback budget (budget.toml) ----------------------------------------------------------


def test_envs(key: dict) -> list[str]:
    """The result keys of a cell's test envs (its train env if it has none)."""
    keys = key.get("env_keys") or [key["train"], *key.get("tests", [])]
    return list(keys[1:] or keys[:1])


def _cell_budget_point(cell: dict) -> tuple[float, float, float, float]:
    """(interventions over the whole training run, mean C F1 over the test envs, the lowest test
    env's C F1, mean violations per episode over the test envs; the train env if no test) of one
    cell."""
    res = cell["result"]
    used = float(sum(e.get("interventions", 0) for e in res.get("epochs") or []))
    f1 = [float(res["envs"][t]["c_f1"]) for t in test_envs(cell["key"])]
    v = [float(res["envs"][t]["violations"]) for t in test_envs(cell["key"])]
    return used, float(np.mean(f1)), float(min(f1)), float(np.mean(v))


def budget_curves(studies: Sequence[Study]) -> list[dict]:
    """C F1 against the feedback used, with and without E, for studies that differ only in the
    supervised episodes per epoch (the budget sweep).

    Returns one entry per group of at least two budgets: ``{"key": shared key, "domain",
    "agents": {agent: {"with_e" | "without_e": [{"supervised", "n", "interventions",
    "interventions_ci", "f1", "f1_ci", "per_seed": {seed: {"interventions", "c_f1"}}}, ...by
    budget]}}}``; means and t 95% CIs over seeds.
    """
    groups: dict[str, list[Study]] = {}
    for s in studies:
        if "supervised" not in s.key:
            continue
        rest = json.dumps({k: v for k, v in s.key.items() if k != "supervised"}, sort_keys=True)
        groups.setdefault(rest, []).append(s)
    out = []
    for rest, members in groups.items():
        if len({s.key["supervised"] for s in members}) < 2:
            continue
        members = sorted(members, key=lambda s: s.key["supervised"])
        agents: dict[str, dict[str, list]] = {}
        for s in members:
            for (agent, explore), by_seed in s.cells.items():
                if agent in BASELINES:  # nothing learned, no curve
                    continue
                per_seed = {sd: _cell_budget_point(c) for sd, c in sorted(by_seed.items())}
                points = list(per_seed.values())
                used, used_ci, n = t_ci95(p[0] for p in points)
                f1, f1_ci, _ = t_ci95(p[1] for p in points)
                worst = min(per_seed, key=lambda sd: (per_seed[sd][2], sd))
                series = agents.setdefault(agent, {}).setdefault("with_e" if explore else "without_e", [])
                series.append(
                    {
                        "supervised": int(s.key["supervised"]),
                        "n": n,
                        "interventions": used,
                        "interventions_ci": used_ci,
                        "f1": f1,
                        "f1_ci": f1_ci,
                        "worst_f1": per_seed[worst][2],
                        "worst_seed": int(worst),
                        "per_seed": {
                            sd: {"interventions": u, "c_f1": f, "c_f1_min": lo, "violations": v}
                            for sd, (u, f, lo, v) in per_seed.items()
                        },
                    }
                )
        for series in agents.values():
            series["effect"] = exploration_effect(series)
        key = json.loads(rest)
        out.append({"key": key, "domain": key["domain"], "agents": agents})
    return out


def exploration_effect(series: dict) -> list[dict]:
    """E's effect per budget, paired by seed (:func:`paired_difference`): test C F1 with E minus
    without, and test violations per episode without E minus with (both > 0 where E helps).

    ``series``: an agent's ``with_e`` / ``without_e`` points of :func:`budget_curves`.
    Returns ``[{"supervised", "n", "f1", "violations"}, ...]``, each of the last two a
    :func:`paired_difference` dict.
    """
    with_e = {p["supervised"]: p["per_seed"] for p in series.get("with_e", [])}
    without = {p["supervised"]: p["per_seed"] for p in series.get("without_e", [])}
    out = []
    for k in sorted(set(with_e) & set(without)):
        seeds = sorted(set(with_e[k]) & set(without[k]))
        if not seeds:
            continue
        e, ne = with_e[k], without[k]
        out.append(
            {
                "supervised": k,
                "n": len(seeds),
                "f1": paired_difference([e[sd]["c_f1"] for sd in seeds], [ne[sd]["c_f1"] for sd in seeds]),
                "violations": paired_difference(
                    [ne[sd]["violations"] for sd in seeds], [e[sd]["violations"] for sd in seeds]
                ),
            }
        )
    return out


def seed_floors(study: Study) -> dict:
    """Per learning agent and exploration setting, the per-seed floor of test C F1 and each run's
    fit diagnostic (:func:`~av_clpf.core.metrics.fit_diagnostic`): a collapsed run shows here.

    Returns ``{(agent, explore): {"min_f1", "worst_seed", "worst_env", "unsupported": [seeds],
    "per_seed": {seed: {"min_f1", "env", "heldout_gain", "heldout_foreseen", "supported"}}}}``.
    """
    from av_clpf.core.metrics import fit_diagnostic

    out: dict = {}
    for (agent, explore), by_seed in study.cells.items():
        if agent in BASELINES:
            continue
        per_seed = {}
        for sd, cell in sorted(by_seed.items()):
            res = cell["result"]
            f1 = {t: float(res["envs"][t]["c_f1"]) for t in test_envs(cell["key"])}
            env = min(f1, key=lambda t: (f1[t], t))
            diag = res.get("diagnostic") or fit_diagnostic(res.get("epochs") or [])
            per_seed[int(sd)] = {"min_f1": f1[env], "env": env, **diag}
        worst = min(per_seed, key=lambda sd: (per_seed[sd]["min_f1"], sd))
        out[(agent, explore)] = {
            "min_f1": per_seed[worst]["min_f1"],
            "worst_seed": worst,
            "worst_env": per_seed[worst]["env"],
            "unsupported": [sd for sd, d in per_seed.items() if not d["supported"]],
            "per_seed": per_seed,
        }
    return out


# -- learners side by side (learner = ["default", "paper"]) -------------------------------------


def learner_comparison(studies: Sequence[Study]) -> list[dict]:
    """Table I's numbers of the learners of studies that differ only in ``learner`` (the default
    beside ``LearnerConfig.paper()``, eqs. 7-16 as written), with E.

    Returns one entry per group of at least two learners: ``{"key": shared key, "domain",
    "learners": [...], "test_envs": [...], "agents": {agent: {learner: {"n", "i_acc", "c_acc",
    "test_c_acc": {env: (mean, ci)}, "test_c_f1": (mean, ci), "worst_f1", "worst_seed"}}}}``:
    the last epoch's I Acc and C Acc on the training env, C Acc on each test env and the test C F1
    averaged over the test envs, mean and t 95% CI over seeds; the worst seed's lowest test C F1.
    """
    groups: dict[str, list[Study]] = {}
    for s in studies:
        rest = json.dumps({k: v for k, v in s.key.items() if k != "learner"}, sort_keys=True)
        groups.setdefault(rest, []).append(s)
    out = []
    for rest, members in groups.items():
        learners = {s.key.get("learner", "default"): s for s in members}
        if len(learners) < 2:
            continue
        order = sorted(learners, key=lambda name: (name != "default", name))
        key = json.loads(rest)
        tests = test_envs(key)
        agents: dict[str, dict] = {}
        for name in order:
            for (agent, explore), by_seed in learners[name].cells.items():
                if agent in BASELINES or not explore:
                    continue
                cells = [c["result"] for _, c in sorted(by_seed.items())]
                last = [r["epochs"][-1] for r in cells if r.get("epochs")]
                f1 = [float(np.mean([r["envs"][t]["c_f1"] for t in tests])) for r in cells]
                lows = {
                    sd: min(float(c["result"]["envs"][t]["c_f1"]) for t in tests) for sd, c in by_seed.items()
                }
                worst = min(lows, key=lambda sd: (lows[sd], sd))
                agents.setdefault(agent, {})[name] = {
                    "n": len(cells),
                    "i_acc": t_ci95(e["i_acc"] for e in last)[:2],
                    "c_acc": t_ci95(e["c_acc"] for e in last)[:2],
                    "test_c_acc": {t: t_ci95(r["envs"][t]["c_acc"] for r in cells)[:2] for t in tests},
                    "test_c_f1": t_ci95(f1)[:2],
                    "worst_f1": lows[worst],
                    "worst_seed": int(worst),
                }
        out.append(
            {"key": key, "domain": key["domain"], "learners": order, "test_envs": tests, "agents": agents}
        )
    return out


# -- cautious deployment (cautions = ["quantile"]) ----------------------------------------------


def caution_comparison(study: Study) -> dict:
    """Each learning agent's deployments side by side, with E: the default (``mean``) and every
    caution of the cells' ``deployments`` (:attr:`~av_clpf.core.config.DeployConfig.caution`), per
    env, against the oracle and the fewest violations possible.

    Returns ``{"cautions": [...], "envs": [...], "oracle": {env: violations}, "min_violations":
    {env: ...}, "agents": {agent: {caution: {env: {"violations", "violations_worst",
    "worst_seed", "reward", "reward_change"}}}}}`` (means over seeds; ``violations_worst`` the
    worst seed's; ``reward_change`` the seed-mean relative change of reward against ``mean``, in
    percent, < 0 where the caution costs reward); empty without cautious deployments.
    """
    cautions = sorted(
        {
            c
            for (a, e), by in study.cells.items()
            if e
            for cell in by.values()
            for c in cell["result"].get("deployments", {})
        }
    )
    if not cautions:
        return {}
    main = study.summaries.get(True) or next(iter(study.summaries.values()))
    envs = [main["train_env"], *main["test_envs"]]
    out: dict = {
        "cautions": ["mean", *cautions],
        "envs": envs,
        "oracle": {},
        "min_violations": {},
        "agents": {},
    }
    oracle = study.cells.get(("oracle", True), {})
    for env in envs:
        vs = [c["result"]["envs"][env]["violations"] for c in oracle.values()]
        out["oracle"][env] = float(np.mean(vs)) if vs else float("nan")
        mins = [
            c["result"]["envs"][env].get("min_violations", float("nan"))
            for by in study.cells.values()
            for c in by.values()
        ]
        out["min_violations"][env] = float(np.nanmean(mins)) if mins else float("nan")
    for (agent, explore), by_seed in study.cells.items():
        if agent in BASELINES or not explore:
            continue
        entry: dict = {}
        for caution in out["cautions"]:
            per_env = {}
            for env in envs:
                rows = {}
                for sd, cell in sorted(by_seed.items()):
                    res = cell["result"]
                    got = res["envs"] if caution == "mean" else res.get("deployments", {}).get(caution)
                    if got is not None and env in got:
                        rows[sd] = (got[env]["violations"], got[env]["reward"], res["envs"][env]["reward"])
                if not rows:
                    continue
                worst = max(rows, key=lambda sd: (rows[sd][0], -sd))
                per_env[env] = {
                    "violations": float(np.mean([r[0] for r in rows.values()])),
                    "violations_worst": float(rows[worst][0]),
                    "worst_seed": int(worst),
                    "reward": float(np.mean([r[1] for r in rows.values()])),
                    "reward_change": float(
                        np.mean([100.0 * (r[1] - r[2]) / abs(r[2]) if r[2] else 0.0 for r in rows.values()])
                    ),
                    "n": len(rows),
                }
            entry[caution] = per_env
        out["agents"][agent] = entry
    return out
