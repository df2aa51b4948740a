"""Tables I-III laid out like the paper's, our numbers beside the paper's, in Markdown (for people;
the CSV files are tidy, :mod:`av_clpf.experiments.reporting.tidy`).

The functions take a ``summary.json``-shaped dict: one seed (``av-clpf reproduce``) or the
seed-aggregated summaries of :mod:`av_clpf.experiments.reporting.aggregate`, whose agent entries carry
``n`` (seeds), ``epochs_ci`` and ``envs_ci``; with n >= 2 a cell reads "mean ± t 95% CI".
"""

from __future__ import annotations

import math

from av_clpf.experiments.reporting import paper


def _pct(x: float | None) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _paper(x: float | None) -> str:
    return "—" if x is None else f"{x:g}"


def _seeds(entry: dict) -> int:
    return int(entry.get("n", 1))


def _ci(entry: dict, section: str, where: int | str, key: str) -> float | None:
    """The over-seeds CI half-width of ``entry[section][where][key]``; None for one seed."""
    if _seeds(entry) < 2:
        return None
    block = entry.get(f"{section}_ci")
    if block is None:
        return None
    try:
        return block[where].get(key)
    except (IndexError, KeyError):
        return None


def _pct_ci(x: float | None, ci: float | None) -> str:
    text = _pct(x)
    return text if ci is None or text == "—" or math.isnan(ci) else f"{text} ± {100 * ci:.1f}"


def _show_paper(summary: dict) -> bool:
    """The paper's numbers are shown unless the summary says its setting is not the paper's."""
    return bool(summary.get("paper", True))


def _epoch_index(entry: dict, epoch: int) -> int:
    for i, e in enumerate(entry["epochs"]):
        if e["epoch"] == epoch:
            return i
    return -1


def _auc_pair(m: dict) -> str:
    return f"{_pct(m.get('i_auc'))} ({_pct(m.get('i_auc_true'))})"


def _epoch(entry: dict, epoch: int) -> dict | None:
    for e in entry["epochs"]:
        if e["epoch"] == epoch:
            return e
    return None


def table1_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """Table I: I Acc / C Acc per epoch on the training env and C Acc on each test env, with
    I AUC, the best I Acc/AUC the true intervention probabilities reach, and C F1."""
    domain = summary["domain"]
    epochs = list(paper.TABLE1_EPOCHS[domain])
    last = max((len(v["epochs"]) for v in summary["agents"].values()), default=0)
    epochs = [e for e in epochs if e <= last] or ([last] if last else [])
    if last and last not in epochs:
        epochs.append(last)
    tests = summary["test_envs"]
    header = ["agent", "metric"] + [f"E{e}" for e in epochs] + [f"{t}" for t in tests]
    rows = []
    for agent, entry in summary["agents"].items():
        if not entry["epochs"]:
            continue
        ref = paper.TABLE1.get(domain, {}).get(agent) if _show_paper(summary) else None
        for label, key, idx in (("I Acc", "i_acc", 0), ("C Acc", "c_acc", 1)):
            cells = []
            for e in epochs:
                m = _epoch(entry, e)
                ours = _pct_ci(m[key], _ci(entry, "epochs", _epoch_index(entry, e), key)) if m else "—"
                p = None
                if ref and e in paper.TABLE1_EPOCHS[domain]:
                    p = ref[idx][paper.TABLE1_EPOCHS[domain].index(e)]
                cells.append(f"{ours} ({_paper(p)})" if ref else ours)
            for i, t in enumerate(tests):
                if key == "c_acc":
                    ours = _pct_ci(entry["envs"][t]["c_acc"], _ci(entry, "envs", t, "c_acc"))
                    cells.append(f"{ours} ({_paper(ref[2][i])})" if ref and i < 3 else ours)
                else:
                    cells.append("")
            rows.append([agent, label] + cells)
        rows.append(
            [agent, "I AUC (true)"] + [_auc_pair(_epoch(entry, e) or {}) for e in epochs] + [""] * len(tests)
        )
        rows.append(
            [agent, "C F1"]
            + [_pct((_epoch(entry, e) or {}).get("c_f1")) for e in epochs]
            + [_pct(entry["envs"][t]["c_f1"]) for t in tests]
        )
        rows.append(
            [agent, "interventions/visit"]
            + [f"{(_epoch(entry, e) or {}).get('intervention_rate', float('nan')):.3f}" for e in epochs]
            + [""] * len(tests)
        )
    ref_entry = next((e for e in summary["agents"].values() if e["epochs"]), None)
    if ref_entry is not None:
        rows.append(
            ["(predict no constraint)", "C Acc"]
            + [_pct((_epoch(ref_entry, e) or {}).get("c_acc_none")) for e in epochs]
            + [_pct(ref_entry["envs"][t]["c_acc_none"]) for t in tests]
        )
        if "phi_rows" in ref_entry["envs"][summary["train_env"]]:
            rows.append(
                ["(distinct phi rows)", "count"]
                + [f"{ref_entry['envs'][summary['train_env']]['phi_rows']:.0f}"] * len(epochs)
                + [f"{ref_entry['envs'][t]['phi_rows']:.0f}" for t in tests]
            )
    return header, rows


def horizon_posterior(entry: dict) -> dict[str, float] | None:
    """p(h | D) after the last epoch of a summary's agent entry (the seed mean in a report)."""
    if "horizon_posterior" in entry:
        return entry["horizon_posterior"]
    return entry["epochs"][-1].get("horizon_posterior") if entry.get("epochs") else None


def horizon_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """The ensemble's posterior over the human's horizon, p(h | D) after the last epoch, per
    learning agent (eq. 15's weights summed per member horizon), and its mode."""
    posts = {a: horizon_posterior(e) for a, e in summary["agents"].items()}
    posts = {a: p for a, p in posts.items() if p}
    hs = sorted({int(h) for p in posts.values() for h in p})
    header = ["agent"] + [f"h={h}" for h in hs] + ["mode"]
    rows = []
    for a, p in posts.items():
        mode = max(p, key=lambda h: p[h])
        rows.append([a] + [f"{p[str(h)]:.3f}" if str(h) in p else "" for h in hs] + [f"h={mode}"])
    return header, rows


def horizon_markdown(summary: dict) -> str:
    header, rows = horizon_rows(summary)
    return (
        f"# Horizon posterior ({summary['domain']}): which h the feedback supports\n\n"
        + _over_seeds(summary)
        + f"p(h | D) of each learner after its last epoch; the simulated human's horizon is "
        f"{summary['human']['horizon']}. h counts state-action pairs (h = 1 is the current pair "
        "only, the reactive learner), so it is eq. 6's upper limit plus one.\n\n" + markdown(header, rows)
    )


def table2_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """Table II: [violations, nominal reward] per episode, 95% CIs, then arrival (goal-reach rate
    and steps per episode), the paper's numbers beside; a last row holds the fewest violations
    possible from the same starts (a shortest path over the true constraints)."""
    domain = summary["domain"]
    envs = [summary["train_env"], *summary["test_envs"]]
    header = ["agent"] + envs
    rows = []
    for agent, entry in summary["agents"].items():
        ref = paper.TABLE2.get(domain, {}).get(agent) if _show_paper(summary) else None
        cells = []
        for i, env in enumerate(envs):
            m = entry["envs"][env]
            v_ci = _ci(entry, "envs", env, "violations")
            r_ci = _ci(entry, "envs", env, "reward")
            ours = (
                f"[{m['violations']:.3f} ± {m['violations_ci95'] if v_ci is None else v_ci:.3f}, "
                f"{m['reward']:.2f} ± {m['reward_ci95'] if r_ci is None else r_ci:.2f}]"
            )
            if "violations_exact" in m:
                ours += f" exact [{m['violations_exact']:.3f}, {m['reward_exact']:.2f}]"
            if "success" in m:
                ours += f" reach {_pct(m['success'])}%, {m['steps']:.1f} steps"
            if ref and i < 4:
                ours += " (—)" if ref[i] is None else f" ([{ref[i][0]:g}, {ref[i][1]:g}])"
            cells.append(ours)
        rows.append([agent] + cells)
    first = next(iter(summary["agents"].values()), None)
    if first is not None and all("min_violations" in first["envs"][e] for e in envs):
        rows.append(
            ["(fewest violations possible)"] + [f"{first['envs'][e]['min_violations']:.3f}" for e in envs]
        )
    return header, rows


WORLD_NAMES = {"highway-env": "highway-env", "sumo": "SUMO"}
"""How the continuous worlds are named in the tables."""
FIDELITY_ABSOLUTE = 0.1
"""The model predicts a world's violations per episode when it is within this of the world's ..."""
FIDELITY_RELATIVE = 0.25
"""... or within this fraction of the world's value, whichever is larger (the faithful-model issue)."""


def table_worlds(summary: dict) -> list[str]:
    """The continuous worlds a summary's agents were also scored in (Table II in the worlds)."""
    for entry in summary["agents"].values():
        for m in entry["envs"].values():
            if m.get("worlds"):
                return [w for w in WORLD_NAMES if w in m["worlds"]]
    return []


def _world_value(entry: dict, env: str, world: str, side: str, key: str) -> tuple[float, float | None]:
    """(mean, 95% CI half-width) of a world's (``side="world"``) or its model's metric: over seeds
    when there are several, else over the episodes."""
    m = entry["envs"][env]["worlds"][world][side]
    ci = None
    if _seeds(entry) >= 2:
        ci = entry.get("envs_ci", {}).get(env, {}).get("worlds", {}).get(world, {}).get(side, {}).get(key)
    elif f"{key}_ci95" in m:
        ci = m[f"{key}_ci95"]
    return float(m.get(key, float("nan"))), ci


def _with_ci(value: float, ci: float | None) -> str:
    return f"{value:.3f}" + ("" if ci is None or math.isnan(ci) else f" ± {ci:.3f}")


def agrees(model: float, world: float) -> bool:
    """The model's violations per episode predict the world's: within max(0.1, 25% of the world's)."""
    return abs(model - world) <= max(FIDELITY_ABSOLUTE, FIDELITY_RELATIVE * abs(world))


def worlds_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """Table II in the worlds: per agent and env, violations per episode in each continuous world
    with its CI, the model calibrated from that world in brackets."""
    envs = [summary["train_env"], *summary["test_envs"]]
    worlds = table_worlds(summary)
    rows = []
    for agent, entry in summary["agents"].items():
        cells = []
        for env in envs:
            if not entry["envs"][env].get("worlds"):
                cells.append("—")
                continue
            parts = []
            for w in worlds:
                v, ci = _world_value(entry, env, w, "world", "violations")
                mv, _ = _world_value(entry, env, w, "model", "violations")
                parts.append(f"{WORLD_NAMES[w]} {_with_ci(v, ci)} [{mv:.3f}]")
            cells.append("; ".join(parts))
        rows.append([agent, *cells])
    return ["agent", *envs], rows


def worlds_markdown(summary: dict) -> str:
    header, rows = worlds_rows(summary)
    worlds = table_worlds(summary)
    n = _seeds(next(iter(summary["agents"].values())))
    how = f"mean ± t 95% CI over {n} seeds" if n >= 2 else "mean ± 95% CI over the world's episodes"
    episodes = next(
        (
            int(m["worlds"][w]["world"].get("episodes", 0))
            for e in summary["agents"].values()
            for m in e["envs"].values()
            if m.get("worlds")
            for w in m["worlds"]
        ),
        0,
    )
    return titled(
        f"Table II in the worlds ({summary['domain']}): violations per episode",
        f"Each agent's deployment driven in {' and '.join(WORLD_NAMES[w] for w in worlds)} ({how}; "
        f"{episodes} episodes per agent, env and world and seed), on the network's model calibrated "
        "from that world; in brackets that model's tabular prediction for the same deployment.",
        header,
        rows,
    )


def fidelity_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """The fidelity table: per (env, agent) and world, the calibrated model's c1 and c2 per episode
    beside the world's, and whether the violations agree (:func:`agrees`)."""
    worlds = table_worlds(summary)
    header = ["env", "agent"]
    for w in worlds:
        name = WORLD_NAMES[w]
        header += [f"violations model / {name}", f"c1 model / {name}", f"c2 model / {name}", "agree"]
    rows = []
    for env in [summary["train_env"], *summary["test_envs"]]:
        for agent, entry in summary["agents"].items():
            if not entry["envs"][env].get("worlds"):
                continue
            cells = [env, agent]
            for w in worlds:
                pair = {}
                for key in ("violations", "c1", "c2"):
                    mv, _ = _world_value(entry, env, w, "model", key)
                    v, ci = _world_value(entry, env, w, "world", key)
                    pair[key] = (mv, v)
                    cells.append(f"{mv:.3f} / {_with_ci(v, ci)}")
                cells.append("yes" if agrees(*pair["violations"]) else "no")
            rows.append(cells)
    return header, rows


def fidelity_markdown(summary: dict) -> str:
    header, rows = fidelity_rows(summary)
    return titled(
        f"Fidelity ({summary['domain']}): the calibrated model against each world",
        "Violations per episode of constraint 1 (c1: too fast where an obstruction is possible) "
        "and constraint 2 (c2: a hard brake at the stop line), the model calibrated from the world "
        f"beside the world itself. `agree`: within max({FIDELITY_ABSOLUTE:g}, "
        f"{FIDELITY_RELATIVE:.0%} of the world's value).",
        header,
        rows,
    )


def titled(title: str, intro: str, header: list[str], rows: list[list[str]]) -> str:
    """A table with its top heading and an explanatory paragraph."""
    return f"# {title}\n\n{intro}\n\n" + markdown(header, rows)


def markdown(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def _over_seeds(summary: dict) -> str:
    """How a multi-seed summary's numbers were formed (empty for one seed)."""
    n = len(summary.get("seeds", ()))
    return f"Mean ± t 95% CI over {n} seeds. " if n >= 2 else ""


def table1_markdown(summary: dict) -> str:
    header, rows = table1_rows(summary)
    return (
        f"# Table I ({summary['domain']}): ours (paper), in percent\n\n"
        + _over_seeds(summary)
        + f"I Acc and C Acc after epoch E_i on `{summary['train_env']}`, C Acc on each test env. "
        "`I AUC (true)`: our intervention model's AUC and, in brackets, the AUC of the simulated "
        "human's true intervention probabilities on the same data (the best reachable). "
        "`C F1` from constraint precision and recall.\n\n" + markdown(header, rows)
    )


def table2_markdown(summary: dict) -> str:
    header, rows = table2_rows(summary)
    n = len(summary.get("seeds", ()))
    how = (
        f"Ours: mean over {n} seeds ± t 95% CI over seeds ({summary['episodes']} randomized episodes "
        "per env and seed)"
        if n >= 2
        else f"Ours: mean ± 95% CI over {summary['episodes']} randomized episodes per env"
    )
    return (
        f"# Table II ({summary['domain']}): [violations, nominal reward] per episode, and arrival\n\n"
        f"{how}; the paper's in brackets. `reach`: the share of episodes that reach the goal "
        "within the episode cap; `steps`: steps per episode (an episode that does not arrive "
        "counts the cap). `exact`: the expected [violations, reward] of the capped absorbing chain "
        "from the same starts (no sampling error in the dynamics). Last row: the fewest violations "
        "possible from the same starts, by a "
        "shortest path over the true constraints.\n\n" + markdown(header, rows)
    )


def table3_rows(domain: str, t3: dict, show_paper: bool = True) -> tuple[list[str], list[list[str]]]:
    """Table III: percent decrease in violations per episode with E versus without.

    ``t3`` is :func:`av_clpf.experiments.reporting.aggregate.table3`'s output. A cell reads
    ``pct [± CI] [v_noE -> v_E] (paper)``; "—" where undefined (no violations without E but
    some with it, in every seed) or where the paper has no number.
    """
    envs = t3["envs"]
    header = ["agent", *envs]
    rows = []
    for agent, row in t3["agents"].items():
        ref = paper.TABLE3.get(domain, {}).get(agent) if show_paper else None
        cells = []
        for i, env in enumerate(envs):
            c = row[env]
            ours = "—" if c["n"] == 0 else f"{c['pct']:.1f}"
            if c["n"] >= 2 and not math.isnan(c["ci"]):
                ours += f" ± {c['ci']:.1f}"
            if c["undefined"]:
                ours += f" ({c['undefined']} undefined)"
            ours += f" [{c['v_no_e']:.3f} → {c['v_e']:.3f}"
            if "diff" in c and c["n"] + c["undefined"] >= 2:
                sep = ", CI excludes 0" if c["separated"] else ""
                ours += f"; paired {c['diff']:+.3f} ± {c['diff_ci']:.3f}{sep}"
            ours += "]"
            if ref is not None:
                ours += f" ({_paper(ref[i] if i < len(ref) else None)})"
            cells.append(ours)
        rows.append([agent, *cells])
    return header, rows


def table3_markdown(domain: str, t3: dict, seeds: int, show_paper: bool = True) -> str:
    header, rows = table3_rows(domain, t3, show_paper)
    how = f"mean ± t 95% CI over {seeds} seeds, paired by seed" if seeds >= 2 else "one seed"
    return (
        f"# Table III ({domain}): percent decrease in violations per episode with E versus without\n\n"
        f"Ours: 100 (v_noE - v_E) / v_noE ({how}); in square brackets the mean violations per "
        "episode without E → with E and, over several seeds, E's effect as the paired difference "
        "v_noE - v_E per seed (mean ± t 95% CI, > 0 where E lowers violations); the paper's in "
        "parentheses. A seed with no violations either way counts as 0; one with none without E "
        "but some with E is undefined and left out of the percentages.\n\n" + markdown(header, rows)
    )


def budget_rows(curve: dict) -> tuple[list[str], list[list[str]]]:
    """The budget sweep as a table: per agent and supervised episodes per epoch, the interventions
    used and the test C F1 with and without E (mean ± t 95% CI over seeds)."""
    header = [
        "agent",
        "episodes/epoch",
        "interventions (E)",
        "C F1 (E)",
        "interventions (no E)",
        "C F1 (no E)",
    ]
    rows = []
    for agent, series in curve["agents"].items():
        by_k: dict[int, dict] = {}
        for label in ("with_e", "without_e"):
            for p in series.get(label, []):
                by_k.setdefault(p["supervised"], {})[label] = p
        for k in sorted(by_k):
            cells = []
            for label in ("with_e", "without_e"):
                p = by_k[k].get(label)
                if p is None:
                    cells += ["", ""]
                else:
                    cells += [
                        f"{p['interventions']:.0f} ± {p['interventions_ci']:.0f}",
                        f"{_pct(p['f1'])} ± {_pct(p['f1_ci'])}",
                    ]
            rows.append([agent, str(k)] + cells)
    return header, rows


def _diff(d: dict, scale: float = 1.0, digits: int = 1) -> str:
    if d["n"] == 0 or math.isnan(d["mean"]):
        return "—"
    text = f"{scale * d['mean']:+.{digits}f}"
    if d["n"] >= 2:
        text += f" ± {scale * d['ci']:.{digits}f}" + (" *" if d["separated"] else "")
    return text


def budget_effect_rows(curve: dict) -> tuple[list[str], list[list[str]]]:
    """E's paired effect per budget (:func:`~av_clpf.experiments.reporting.aggregate.exploration_effect`)
    and the worst seed's test C F1 with and without E."""
    header = [
        "agent",
        "episodes/epoch",
        "seeds",
        "C F1 E - no E [points]",
        "violations no E - E [per episode]",
        "worst seed C F1 (E)",
        "worst seed C F1 (no E)",
    ]
    rows = []
    for agent, series in curve["agents"].items():
        worst = {
            label: {p["supervised"]: p for p in series.get(label, [])} for label in ("with_e", "without_e")
        }
        for eff in series.get("effect", []):
            k = eff["supervised"]
            cells = []
            for label in ("with_e", "without_e"):
                p = worst[label].get(k)
                cells.append("—" if p is None else f"{_pct(p['worst_f1'])} (seed {p['worst_seed']})")
            rows.append(
                [
                    agent,
                    str(k),
                    str(eff["n"]),
                    _diff(eff["f1"], 100.0),
                    _diff(eff["violations"], 1.0, 3),
                    *cells,
                ]
            )
    return header, rows


def budget_markdown(curve: dict) -> str:
    header, rows = budget_rows(curve)
    text = (
        f"# Feedback budget ({curve['domain']}): C F1 against the interventions used, with and "
        "without E\n\nMean ± t 95% CI over seeds. C F1 in percent, averaged over the test envs; "
        "interventions summed over every training epoch.\n\n" + markdown(header, rows)
    )
    eh, er = budget_effect_rows(curve)
    if er:
        text += (
            "\n\nE's effect, paired by seed (the same seed with and without E): mean ± t 95% CI of "
            "the per-seed differences, * where the CI excludes 0. Test C F1 averaged over the test "
            "envs; worst seed: the lowest C F1 of any test env and seed.\n\n" + markdown(eh, er)
        )
    return text


def floors_rows(floors: dict) -> tuple[list[str], list[list[str]]]:
    """Per learning agent and exploration setting: the lowest test C F1 of any seed (and where), and
    the runs the fit diagnostic flags (:func:`~av_clpf.experiments.reporting.aggregate.seed_floors`)."""
    header = [
        "agent",
        "E",
        "seeds",
        "lowest test C F1 (seed, env)",
        "per-seed lowest test C F1",
        "held-out gain [nats/visit]",
        "interventions foreseen",
        "flagged rows unseen",
        "not supported",
    ]
    rows = []
    for (agent, explore), f in floors.items():
        per = f["per_seed"]
        gains = [d["heldout_gain"] for d in per.values() if math.isfinite(d["heldout_gain"])]
        seen = [d["heldout_foreseen"] for d in per.values() if math.isfinite(d["heldout_foreseen"])]
        unseen = [d["unsupported"] for d in per.values() if math.isfinite(d.get("unsupported", math.nan))]
        rows.append(
            [
                agent,
                "yes" if explore else "no",
                str(len(per)),
                f"{_pct(f['min_f1'])} (seed {f['worst_seed']}, {f['worst_env']})",
                " ".join(_pct(d["min_f1"]) for d in per.values()),
                f"{min(gains):.3f} .. {max(gains):.3f}" if gains else "—",
                f"{_pct(min(seen))} .. {_pct(max(seen))}" if seen else "—",
                f"{_pct(min(unseen))} .. {_pct(max(unseen))}" if unseen else "—",
                ", ".join(f"seed {sd}" for sd in f["unsupported"]) or "none",
            ]
        )
    return header, rows


def floors_markdown(name: str, floors: dict) -> str:
    return titled(
        f"Per-seed floors and fit diagnostic ({name})",
        "Test C F1 in percent, the lowest test env of each seed (seeds in order). Fit diagnostic "
        "(`diagnostic` in each run's metrics.json): each epoch's model scored on the next epoch's "
        "feedback before it is fitted to it, over the second half of training; the held-out gain "
        "is its log-likelihood per visit minus a constant rate's, the interventions foreseen the "
        "fraction it predicted above that rate. A run is *not supported* by its own feedback when "
        "the gain is <= 0 or fewer than half the interventions were foreseen. Flagged rows unseen: "
        "the fraction of the feature rows the final C-hat flags that no feedback reached "
        "(extrapolation the held-out scores cannot check; right or wrong).",
        *floors_rows(floors),
    )


def _mean_ci(pair: tuple[float, float]) -> str:
    m, ci = pair
    return _pct_ci(m, ci if ci else None)


def learners_rows(comparison: dict) -> tuple[list[str], list[list[str]]]:
    """Table I of the learners side by side
    (:func:`~av_clpf.experiments.reporting.aggregate.learner_comparison`)."""
    tests = comparison["test_envs"]
    header = ["agent", "learner", "seeds", "I Acc (last epoch)", "C Acc (last epoch)"]
    header += [f"C Acc {t}" for t in tests] + ["test C F1", "worst seed C F1"]
    rows = []
    for agent, by_learner in comparison["agents"].items():
        for name in comparison["learners"]:
            e = by_learner.get(name)
            if e is None:
                continue
            rows.append(
                [agent, name, str(e["n"]), _mean_ci(e["i_acc"]), _mean_ci(e["c_acc"])]
                + [_mean_ci(e["test_c_acc"][t]) for t in tests]
                + [_mean_ci(e["test_c_f1"]), f"{_pct(e['worst_f1'])} (seed {e['worst_seed']})"]
            )
    return header, rows


def learners_markdown(comparison: dict) -> str:
    return titled(
        f"Table I ({comparison['domain']}): the default learner beside the paper's (eqs. 7-16 as written)",
        "`default`: `LearnerConfig()`; `paper`: `LearnerConfig.paper()` (a free MLP I_theta2, L_f + "
        "L_c of eq. 12, members at D_h's quantiles, w_k ~ Acc(I_k), E = H(C-hat)). Percent, mean ± t "
        "95% CI over seeds, with E; test C F1 averaged over the test envs; worst seed: the lowest "
        "test env's C F1 of any seed.",
        *learners_rows(comparison),
    )


def cautions_rows(comparison: dict) -> tuple[list[str], list[list[str]]]:
    """Deployments side by side (:func:`~av_clpf.experiments.reporting.aggregate.caution_comparison`):
    per agent, deployment and env, violations per episode (worst seed) and the reward change."""
    envs = comparison["envs"]
    header = ["agent", "deployment", *envs]
    rows = [
        ["oracle", "mean", *(f"{comparison['oracle'][e]:.3f}" for e in envs)],
        ["fewest possible", "", *(f"{comparison['min_violations'][e]:.3f}" for e in envs)],
    ]
    for agent, by_caution in comparison["agents"].items():
        for caution in comparison["cautions"]:
            cells = []
            for env in envs:
                c = by_caution.get(caution, {}).get(env)
                if c is None:
                    cells.append("—")
                    continue
                text = f"{c['violations']:.3f} (worst {c['violations_worst']:.3f}, seed {c['worst_seed']})"
                if caution != "mean":
                    text += f", reward {c['reward_change']:+.1f} %"
                cells.append(text)
            rows.append([agent, caution, *cells])
    return header, rows


def cautions_markdown(name: str, comparison: dict) -> str:
    return titled(
        f"Cautious deployment ({name}): violations per episode by how deployment reads C-hat",
        "`mean`: eq. 15's weighted vote (the default); `quantile`: the weighted upper quantile of the "
        "members' C-hat (`DeployConfig.caution_quantile`). Mean over seeds with E, the worst seed "
        "beside it; reward: the seed-mean change of reward per episode against `mean`. The oracle "
        "deploys the true constraints; fewest possible: a shortest path over them from the same "
        "starts.",
        *cautions_rows(comparison),
    )
