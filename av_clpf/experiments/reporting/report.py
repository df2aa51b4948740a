"""``av-clpf report DIR``: one Markdown report of a batch directory, beside the paper's numbers.

    DIR/report/README.md             every table beside the paper's, every figure, failed cells
    DIR/report/summary.json          the seed-aggregated studies and Table III, machine-readable
    DIR/report/STUDY/table1.md, .csv Table I: I Acc / C Acc per epoch, C Acc on test envs
    DIR/report/STUDY/table2.md, .csv Table II: [violations, reward] per episode
    DIR/report/STUDY/table2_worlds.md, .csv  Table II in highway-env and SUMO (sweeps with worlds)
    DIR/report/STUDY/fidelity.md     each world's calibrated model against the world, c1 and c2
    DIR/report/STUDY/horizons.md, .csv  the learners' posterior over the human's horizon
    DIR/report/STUDY/floors.md       per-seed floors of test C F1 and each run's fit diagnostic
    DIR/report/STUDY/cautions.md     deployments side by side by DeployConfig.caution (if any)
    DIR/report/STUDY/table2_no_e.md, .csv  Table II of the ablation runs without E (if any)
    DIR/report/STUDY/table3.md, .csv Table III: percent decrease in violations with E (if any)
    DIR/report/STUDY/findings.md     the paper's claims checked against our means
    DIR/report/STUDY/table1.png      Table I as curves, CI bands over seeds
    DIR/report/STUDY/table2.png      Table II as a scatter, one panel per env
    DIR/report/STUDY/heatmaps.png    Fig. 2 (box-pushing)
    DIR/report/budget-DOMAIN/        the budget sweep's curves and E's paired effect, budget.csv (if any)
    DIR/report/learners-DOMAIN/      Table I of the default learner beside the paper's (if any)

STUDY is the domain (suffixed ``-2``, ``-3`` ... if a sweep holds several settings of it).
The Markdown tables are for people; every CSV is tidy, one row per (agent, env, metric, seed or
aggregate) (:mod:`~av_clpf.experiments.reporting.tidy`).
"""

from __future__ import annotations

from pathlib import Path

from av_clpf.experiments.reporting import aggregate
from av_clpf.progress import Progress

# Heavier modules (torch via av_clpf.experiments.runs, matplotlib) are imported once the batch directory
# has been read, so that a bad DIR fails fast.

REPORT_DIR = "report"
"""Folder of the report inside the batch directory."""
ERROR_CHARS = 160
"""Longest error message shown per failed cell in README.md [characters]."""


def _demote(md: str, level: int = 3) -> str:
    """Turn a table's top heading into a level-``level`` heading for README.md."""
    return "\n".join("#" * level + line[1:] if line.startswith("# ") else line for line in md.splitlines())


def _describe(study: aggregate.Study) -> str:
    k = study.key
    h = k.get("human", {})
    tests = ", ".join(f"`{t}`" for t in k.get("tests", []))
    return (
        f"train `{k['train']}`, tests {tests or 'none'}; human eps {h.get('eps')}, horizon "
        f"{h.get('horizon')}, beta {h.get('beta')}; {k.get('epochs')} epochs of "
        f"{k.get('supervised', 100)} supervised episodes, learner {k.get('learner', 'default')}, "
        f"{k.get('episodes')} evaluation episodes per env"
    )


def _write_table(folder: Path, name: str, md: str, csv: str | None) -> None:
    """``name.md`` (for people) and, if given, ``name.csv`` (tidy, :mod:`.tidy`)."""
    from av_clpf.files import atomic_write

    atomic_write(folder / f"{name}.md", md)
    if csv is not None:
        atomic_write(folder / f"{name}.csv", csv)


def _seed_entries(study: aggregate.Study, explore: bool) -> dict[str, dict[int, dict]]:
    """agent -> seed -> that seed's result (the cells of one exploration setting)."""
    return {
        a: {seed: cell["result"] for seed, cell in by_seed.items()}
        for (a, e), by_seed in study.cells.items()
        if e == explore
    }


def _study_section(study: aggregate.Study, out: Path, report: Path) -> tuple[list[str], dict]:
    """Write one study's tables and figures; return its README lines and JSON entry."""
    from av_clpf.experiments.reporting import figures, tables, tidy
    from av_clpf.experiments.reporting.findings import best_proactive, findings
    from av_clpf.files import atomic_write

    folder = report / study.name
    folder.mkdir(parents=True, exist_ok=True)
    main = study.summaries.get(True) or study.summaries[False]
    domain = main["domain"]
    n = len(main["seeds"])
    lines = [
        f"## {study.name}",
        "",
        f"{_describe(study)}. Seeds: {n} ({', '.join(map(str, main['seeds']))}).",
        "",
    ]
    if not main["paper"]:
        lines += ["Not the paper's setting, so the paper's numbers are not shown.", ""]
    entry: dict = {"key": study.key, "summaries": {}}
    for explore, s in study.summaries.items():
        entry["summaries"]["with_e" if explore else "without_e"] = s

    explore = main["exploration"]
    csvs = tidy.study_csvs(main, _seed_entries(study, explore), over_seeds=True)
    _write_table(folder, "table1", tables.table1_markdown(main), csvs["table1"])
    _write_table(folder, "table2", tables.table2_markdown(main), csvs["table2"])
    lines += [_demote(tables.table1_markdown(main)), ""]
    if figures.plot_table1(main, folder / "table1.png"):
        lines += [f"![Table I as curves]({study.name}/table1.png)", ""]
    lines += [_demote(tables.table2_markdown(main)), ""]
    figures.plot_table2(main, folder / "table2.png")
    lines += [f"![Table II as a scatter]({study.name}/table2.png)", ""]
    if tables.table_worlds(main):
        _write_table(folder, "table2_worlds", tables.worlds_markdown(main), csvs.get("table2_worlds"))
        _write_table(folder, "fidelity", tables.fidelity_markdown(main), None)
        lines += [_demote(tables.worlds_markdown(main)), "", _demote(tables.fidelity_markdown(main)), ""]
    if tables.horizon_rows(main)[1]:
        _write_table(folder, "horizons", tables.horizon_markdown(main), csvs.get("horizons"))
        lines += [_demote(tables.horizon_markdown(main)), ""]

    cautious = aggregate.caution_comparison(study)
    if cautious:
        md = tables.cautions_markdown(study.name, cautious)
        _write_table(folder, "cautions", md, None)
        entry["cautions"] = cautious
        lines += [_demote(md), ""]

    floors = aggregate.seed_floors(study)
    if floors:
        md = tables.floors_markdown(study.name, floors)
        _write_table(folder, "floors", md, None)
        entry["floors"] = {f"{a} {'E' if e else 'no E'}": f for (a, e), f in floors.items()}
        lines += [_demote(md), ""]

    if False in study.summaries and True in study.summaries:
        no_e = study.summaries[False]
        md = tables.table2_markdown(no_e).replace("# Table II", "# Table II without E (w_E = 0)", 1)
        rows = tidy.table2_rows(no_e, _seed_entries(study, False))
        _write_table(folder, "table2_no_e", md, tidy.table_csv(tidy.TABLE2_COLUMNS, rows))
        t3 = aggregate.table3(study)
        entry["table3"] = t3
        if t3["agents"]:
            md3 = tables.table3_markdown(domain, t3, n, main["paper"])
            rows3 = tidy.table3_rows(domain, t3, main["paper"])
            _write_table(folder, "table3", md3, tidy.table_csv(tidy.TABLE3_COLUMNS, rows3))
            link = f"{study.name}/table2_no_e.md"
            lines += [_demote(md3), "", f"Table II of the runs without E: [{link}]({link}).", ""]

    if domain == "box-pushing":
        best = best_proactive(main)
        shown = [a for a in ("reactive", best) if a]
        scenarios = [study.key["train"], *study.key.get("tests", [])]
        models = _seed_models(main, shown, out / "runs")
        if models and figures.plot_fig2(main, scenarios, models, folder / "heatmaps.png"):
            lines += [
                "### Fig. 2: constraint inference (box-pushing)",
                "",
                "Fraction of (goal, action) pairs per cell predicted constrained (C-hat > mu), "
                f"mean over seeds: true constraints, `reactive` and the best proactive agent `{best}`.",
                "",
                f"![Fig. 2 heatmaps]({study.name}/heatmaps.png)",
                "",
            ]

    checks = findings(main)
    main["findings"] = [{"claim": c, "holds": ok} for c, ok in checks]
    find_md = [f"### Findings ({study.name}): the paper's claims against our means", ""]
    find_md += [f"- [{'x' if ok else ' '}] {c}" for c, ok in checks] or [
        "- (no claim applies to these agents)"
    ]
    atomic_write(folder / "findings.md", "\n".join(find_md) + "\n")
    lines += find_md + [""]
    return lines, entry


def _seed_models(summary: dict, agents: list[str], runs_dir: Path) -> dict[str, list]:
    """The trained ensembles of ``agents``, one per seed, from the cells' run directories."""
    from av_clpf.experiments.runs import load_run

    models: dict[str, list] = {}
    for a in agents:
        entry = summary["agents"].get(a)
        if entry is None:
            continue
        loaded = [load_run(runs_dir / rid)[1] for rid in entry["runs"].values() if (runs_dir / rid).is_dir()]
        if loaded:
            models[a] = loaded
    return models


def _failed_section(cells: aggregate.BatchCells) -> list[str]:
    if not cells.failed and not cells.missing:
        return []
    lines = ["## Failed and missing cells", ""]
    if cells.failed:
        lines += ["| cell | domain | agent | seed | exploration | error |", "|---|---|---|---|---|---|"]
        for c in cells.failed:
            k = c["key"]
            err = " ".join(str(c.get("error") or c.get("status")).split())[:ERROR_CHARS].replace("|", "\\|")
            lines.append(
                f"| `{c.get('id')}` | {k.get('domain')} | {k.get('agent')} | {k.get('seed')} | "
                f"{k.get('exploration', True)} | {err} |"
            )
        lines.append("")
    if cells.missing:
        lines += [f"Not run (no cell file): {', '.join(f'`{i}`' for i in cells.missing)}.", ""]
    return lines


def _cross_study_sections(kind: str, entries: list[dict], report: Path, write) -> list[str]:
    """One README section and folder ``KIND-DOMAIN[-i]`` per entry; ``write(entry, folder)`` writes
    the folder's files and returns the section's lines after its heading."""
    lines: list[str] = []
    for i, entry in enumerate(entries):
        name = f"{kind}-{entry['domain']}" + (f"-{i + 1}" if i else "")
        folder = report / name
        folder.mkdir(parents=True, exist_ok=True)
        lines += [f"## {name}", "", *write(entry, folder, name)]
    return lines


def _budget_section(studies: list[aggregate.Study], report: Path, doc: dict) -> list[str]:
    """The budget sweep's curves (C F1 against interventions used, with and without E) and E's
    paired effect, if the batch holds studies that differ only in the supervised episodes per epoch."""
    from av_clpf.experiments.reporting import figures, tables, tidy

    def write(curve: dict, folder: Path, name: str) -> list[str]:
        md = tables.budget_markdown(curve)
        _write_table(folder, "budget", md, tidy.table_csv(tidy.BUDGET_COLUMNS, tidy.budget_rows(curve)))
        lines = [_demote(md), ""]
        if figures.plot_budget(curve, folder / "budget.png"):
            lines += [f"![C F1 against the feedback used]({name}/budget.png)", ""]
        return lines

    doc["budget"] = aggregate.budget_curves(studies)
    return _cross_study_sections("budget", doc["budget"], report, write)


def _learners_section(studies: list[aggregate.Study], report: Path, doc: dict) -> list[str]:
    """Table I of the learners side by side, if the batch holds studies that differ only in the
    learner (``learner = ["default", "paper"]``)."""
    from av_clpf.experiments.reporting import tables

    def write(comparison: dict, folder: Path, name: str) -> list[str]:
        md = tables.learners_markdown(comparison)
        _write_table(folder, "table1", md, None)
        return [_demote(md), ""]

    doc["learners"] = aggregate.learner_comparison(studies)
    return _cross_study_sections("learners", doc["learners"], report, write)


def write_report(out: Path) -> Path:
    """Aggregate the batch directory ``out`` over seeds and write ``out/report/`` (see module doc).

    Returns:
        The path of ``out/report/README.md``.

    Raises:
        InputError: If ``out`` is missing, not a batch directory, or holds no cell that ran.
    """
    from av_clpf.files import atomic_write, write_json

    out = Path(out)
    cells = aggregate.read_cells(out)
    studies = aggregate.group_studies(cells.ok)
    report = out / REPORT_DIR
    report.mkdir(parents=True, exist_ok=True)
    seconds = sum(float(c.get("seconds") or 0.0) for c in cells.ok + cells.failed)
    lines = [
        "# MB-CLPF reproduction report",
        "",
        f"Batch directory `{out}`, sweep fingerprint `{cells.sweep.get('fingerprint')}`. "
        f"Cells: {len(cells.ok)} ok, {len(cells.failed)} failed, {len(cells.missing)} not run; "
        f"{seconds:.0f} s of cell compute in total.",
        "",
        "Our numbers first, the paper's (Basich, Mahmud and Zilberstein) in brackets; percent "
        "unless stated. Intervals over seeds are Student-t 95% CIs; with one seed, Table II "
        'shows the 95% CI over evaluation episodes instead. "—" marks a cell the paper lacks.',
        "",
    ]
    lines += [f"- [{s.name}](#{s.name})" for s in studies] + [""]
    lines += _failed_section(cells)
    doc: dict = {
        "sweep": cells.sweep,
        "failed": [c.get("id") for c in cells.failed],
        "missing": cells.missing,
    }
    doc["studies"] = {}
    with Progress(len(studies), "report") as progress:
        for study in studies:
            section, entry = _study_section(study, out, report)
            lines += section
            doc["studies"][study.name] = entry
            progress.advance()
    lines += _budget_section(studies, report, doc)
    lines += _learners_section(studies, report, doc)
    write_json(report / "summary.json", doc)
    readme = report / "README.md"
    atomic_write(readme, "\n".join(lines).rstrip() + "\n")
    return readme
