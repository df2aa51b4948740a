"""Aggregation over seeds (Tables I-III), report files and figures, and the bench e2e section.

Most tests run on synthetic batch directories in the batch engine's format, with numbers
chosen so that means and Student-t CIs can be checked by hand.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from av_clpf.errors import InputError
from av_clpf.experiments.reporting import aggregate, paper, tables
from av_clpf.experiments.reporting.report import write_report

ENVS = ["train", "test1", "test2", "test3"]
T975_2 = 4.302652729749464
"""Student's t quantile 0.975 with 2 degrees of freedom."""


def _epochs(n: int, c_acc: float) -> list[dict]:
    return [
        {"epoch": e, "i_acc": 0.5 + 0.01 * e, "i_auc": 0.8, "c_acc": c_acc, "c_f1": 0.5, "c_acc_none": 0.9,
         "interventions": 10, "intervention_rate": 0.3, "i_auc_true": 0.9, "member_horizons": [1, 2]}
        for e in range(1, n + 1)
    ]  # fmt: skip


def _env(violations: float, reward: float, c_acc: float = 0.9) -> dict:
    return {
        "violations": violations, "violations_ci95": 0.01, "reward": reward, "reward_ci95": 0.05,
        "success": 1.0, "steps": 5.0, "episodes": 100, "c_acc": c_acc, "c_f1": 0.5,
        "c_precision": 0.5, "c_recall": 0.5, "c_acc_none": 0.9,
    }  # fmt: skip


def _cell(agent: str, seed: int, explore: bool, violations: float, status: str = "ok") -> dict:
    key = {
        "domain": "box-pushing", "train": "train", "tests": ENVS[1:], "env_keys": ENVS, "agent": agent,
        "human": {"eps": 0.1, "horizon": "H=3", "beta": [1.0]}, "seed": seed, "exploration": explore,
        "epochs": 3, "episodes": 100,
    }  # fmt: skip
    cid = f"{agent}-{seed}-{int(explore)}".replace("(", "_").replace(")", "_").replace(",", "_")
    learner = agent not in ("ignorant", "oracle")
    result = {
        "epochs": _epochs(3, 0.9 + 0.01 * seed) if learner else [],
        "envs": {e: _env(violations + i, -3.0 - seed, 0.9 + 0.01 * seed) for i, e in enumerate(ENVS)},
    }
    ok = status == "ok"
    return {
        "format": 1, "id": cid, "key": key, "status": status, "seconds": 1.0,
        "result": result if ok else None, "error": None if ok else "RuntimeError: boom", "traceback": None,
    }  # fmt: skip


def write_batch(out: Path, cells: list[dict], listed_extra: tuple[str, ...] = ()) -> Path:
    (out / "cells").mkdir(parents=True)
    for c in cells:
        (out / "cells" / f"{c['id']}.json").write_text(json.dumps(c))
    ids = [c["id"] for c in cells] + list(listed_extra)
    (out / "sweep.json").write_text(
        json.dumps({"format": 1, "fingerprint": "abc", "sweep": {}, "cells": ids})
    )
    return out


@pytest.fixture
def batch(tmp_path) -> Path:
    cells = []
    for seed in (0, 1, 2):
        cells.append(_cell("ignorant", seed, True, 2.0 + 0.1 * seed))
        for agent, v_e, v_no in (("reactive", 0.5, 1.0), ("U(1,4)", 0.1, 0.4)):
            cells.append(_cell(agent, seed, True, v_e + 0.1 * seed))
            cells.append(_cell(agent, seed, False, v_no + 0.1 * seed))
    cells.append(_cell("U(1,5)", 0, True, 0.0, status="failed"))
    return write_batch(tmp_path / "batch", cells, listed_extra=("never-ran",))


def test_t_ci95_by_hand():
    m, h, n = aggregate.t_ci95([1.0, 2.0, 3.0])
    assert (m, n) == (2.0, 3) and h == pytest.approx(T975_2 * 1.0 / math.sqrt(3))
    assert aggregate.t_ci95([5.0]) == (5.0, 0.0, 1)
    assert aggregate.t_ci95([float("nan"), 4.0, 6.0])[:2] == pytest.approx((5.0, 12.706204736 * 1.0))
    assert math.isnan(aggregate.t_ci95([])[0])


def test_percent_decrease_guards():
    assert aggregate.percent_decrease(0.4, 0.1) == pytest.approx(75.0)
    assert aggregate.percent_decrease(0.0, 0.0) == 0.0
    assert math.isnan(aggregate.percent_decrease(0.0, 0.2))
    assert aggregate.percent_decrease(0.1, 0.2) == pytest.approx(-100.0)


def test_grouping_means_and_cis(batch):
    cells = aggregate.read_cells(batch)
    assert len(cells.ok) == 15 and [c["id"] for c in cells.failed] == ["U_1_5_-0-1"]
    assert cells.missing == ["never-ran"]
    (study,) = aggregate.group_studies(cells.ok)
    assert study.name == "box-pushing" and set(study.summaries) == {True, False}
    with_e = study.summaries[True]
    assert with_e["paper"] and with_e["seeds"] == [0, 1, 2]
    assert list(with_e["agents"]) == ["ignorant", "reactive", "U(1,4)"]
    assert list(study.summaries[False]["agents"]) == ["reactive", "U(1,4)"]
    u = with_e["agents"]["U(1,4)"]
    assert u["n"] == 3 and u["runs"] == {"0": "U_1_4_-0-1", "1": "U_1_4_-1-1", "2": "U_1_4_-2-1"}
    # violations on test2 per seed: 0.1 + 2 + 0.1 s -> mean 2.2, sd 0.1
    assert u["envs"]["test2"]["violations"] == pytest.approx(2.2)
    assert u["envs_ci"]["test2"]["violations"] == pytest.approx(T975_2 * 0.1 / math.sqrt(3))
    assert u["envs"]["train"]["reward"] == pytest.approx(-4.0)
    assert u["epochs"][1]["epoch"] == 2 and u["epochs"][1]["i_acc"] == pytest.approx(0.52)
    assert u["epochs_ci"][1]["i_acc"] == 0.0  # the same in every seed
    assert u["epochs"][0]["c_acc"] == pytest.approx(0.91)
    assert "member_horizons" not in u["epochs"][0]  # lists are not averaged


def test_table3_paired_by_seed(batch):
    (study,) = aggregate.group_studies(aggregate.read_cells(batch).ok)
    t3 = aggregate.table3(study)
    assert list(t3["agents"]) == ["reactive", "U(1,4)"] and t3["envs"] == ENVS
    # U(1,4) on train, seed s: without E 0.4 + 0.1 s, with E 0.1 + 0.1 s
    pcts = [100 * 0.3 / (0.4 + 0.1 * s) for s in range(3)]
    c = t3["agents"]["U(1,4)"]["train"]
    m, h, n = aggregate.t_ci95(pcts)
    assert c["pct"] == pytest.approx(m) and c["ci"] == pytest.approx(h) and c["n"] == 3
    assert c["v_no_e"] == pytest.approx(0.5) and c["v_e"] == pytest.approx(0.2)
    # E's paired effect v_noE - v_E: 0.3 on every seed, so a CI of width 0 that excludes 0
    assert c["diff"] == pytest.approx(0.3) and c["diff_ci"] == pytest.approx(0.0, abs=1e-12)
    assert c["separated"]
    header, rows = tables.table3_rows("box-pushing", t3)
    assert header == ["agent", *ENVS]
    expected = f"{m:.1f} ± {h:.1f} [0.500 → 0.200; paired +0.300 ± 0.000, CI excludes 0] (40.2)"
    assert rows[1][0] == "U(1,4)" and rows[1][1].startswith(expected)


def test_seed_floors_name_the_worst_seed_and_unsupported_runs(batch):
    (study,) = aggregate.group_studies(aggregate.read_cells(batch).ok)
    cell = study.cells[("U(1,4)", True)][1]
    cell["result"]["envs"]["test2"]["c_f1"] = 0.2  # seed 1 collapses on test2
    cell["result"]["diagnostic"] = {"heldout_gain": -0.1, "heldout_foreseen": 0.3, "supported": False}
    floors = aggregate.seed_floors(study)
    assert ("ignorant", True) not in floors
    f = floors[("U(1,4)", True)]
    assert (f["min_f1"], f["worst_seed"], f["worst_env"]) == (0.2, 1, "test2")
    # the fixture's epochs carry no held-out scores: every other run is flagged too
    assert f["unsupported"] == [0, 1, 2]
    _, rows = tables.floors_rows(floors)
    row = next(r for r in rows if r[:2] == ["U(1,4)", "yes"])
    assert row[3] == "20.0 (seed 1, test2)" and row[4] == "50.0 20.0 50.0"


def test_paired_difference_separates_only_outside_the_ci():
    # differences 1, 2, 3: mean 2, sd 1, t(2) CI 4.303 / sqrt(3) = 2.48 > 2: not separated
    d = aggregate.paired_difference([2.0, 4.0, 6.0], [1.0, 2.0, 3.0])
    assert d["mean"] == pytest.approx(2.0) and d["n"] == 3
    assert d["ci"] == pytest.approx(T975_2 / math.sqrt(3)) and not d["separated"]
    # differences 2, 2.1, 1.9: CI 0.248 < 2
    d = aggregate.paired_difference([3.0, 3.1, 2.9], [1.0, 1.0, 1.0])
    assert d["separated"] and d["mean"] == pytest.approx(2.0)
    assert not aggregate.paired_difference([1.0], [0.0])["separated"]  # one seed: no CI


def test_tables_show_mean_ci_and_paper(batch):
    (study,) = aggregate.group_studies(aggregate.read_cells(batch).ok)
    s = study.summaries[True]
    header, rows = tables.table2_rows(s)
    row = next(r for r in rows if r[0] == "U(1,4)")
    ci = T975_2 * 0.1 / math.sqrt(3)
    expected = (
        f"[0.200 ± {ci:.3f}, -4.00 ± {T975_2 / math.sqrt(3):.2f}] reach 100.0%, 5.0 steps ([0.13, -2.88])"
    )
    assert row[1] == expected
    md = tables.table1_markdown(s)
    assert "over 3 seeds" in md and "| U(1,4) | C Acc | 91.0 ± " in md
    # the paper lacks a Table II row for AV's tN(4,0.5): rendered as "—" cells, not crashes
    assert paper.TABLE2["av"]["tN(4,0.5)"][0] is None
    s_av = json.loads(json.dumps(s))
    s_av["domain"] = "av"
    s_av["agents"] = {"tN(3.5,2.5)": s["agents"]["U(1,4)"]}
    _, rows1 = tables.table1_rows(s_av)
    assert rows1[0][0] == "tN(3.5,2.5)" and "(—)" in rows1[0][3]  # E3 is not one of the AV paper's epochs


def _arrival_summary() -> dict:
    """One seed, the paper's envs and an arrival env where 2 violations per episode are unavoidable."""
    envs = [*ENVS, "unavoidable"]

    def entry(violations, success, steps):
        return {
            "epochs": [],
            "envs": {
                e: {
                    **_env(violations, -steps),
                    "success": success,
                    "steps": steps,
                    "min_violations": 2.0 if e == "unavoidable" else 0.0,
                }
                for e in envs
            },
        }

    return {
        "domain": "box-pushing", "train_env": "train", "test_envs": envs[1:], "paper": True,
        "agents": {"reactive": entry(2.5, 0.80, 40.0), "U(1,4)": entry(2.1, 1.0, 9.0),
                   "oracle": entry(2.0, 1.0, 5.0)},
    }  # fmt: skip


def test_arrival_in_table2_and_findings():
    from av_clpf.experiments.reporting.findings import arrival_findings

    s = _arrival_summary()
    header, rows = tables.table2_rows(s)
    assert header[-1] == "unavoidable"
    assert rows[-1] == ["(fewest violations possible)", "0.000", "0.000", "0.000", "0.000", "2.000"]
    reactive = next(r for r in rows if r[0] == "reactive")
    assert "reach 80.0%, 40.0 steps ([0.62, -3.04])" in reactive[2]
    assert reactive[5].endswith("steps")  # no paper number for the fifth env
    checks = dict(arrival_findings(s))
    assert checks["test1: reactive reaches the goal in 80.0% of episodes (< 95%)"] is False
    assert checks["test1: U(1,4) takes 1.80 x the oracle's steps (> 1.5)"] is False
    assert checks["unavoidable: oracle violations 2.000 within 10% of the fewest possible 2.000"] is True
    assert checks["unavoidable: U(1,4) violations 2.100 within 10% of the fewest possible 2.000"] is True
    assert not any(c.startswith("test1: ") and "fewest" in c for c in checks)  # nothing unavoidable there
    s["agents"]["reactive"]["envs"]["train"]["success"] = 1.0
    s["agents"]["U(1,4)"]["envs"]["train"]["steps"] = 7.0
    checks = dict(arrival_findings(s))
    assert checks["train: every agent reaches the goal in >= 95% of episodes (100.0% lowest)"] is True
    assert (
        checks["train: the oracle and proactive agents take <= 1.5 x the oracle's steps (1.40 most)"] is True
    )


def test_arrival_test_envs_after_the_papers_keep_the_paper_setting(tmp_path):
    cells = [_cell("U(1,4)", 0, True, 0.1)]
    cells[0]["key"]["tests"] = [*ENVS[1:], "unavoidable"]
    cells[0]["key"]["env_keys"] = [*ENVS, "unavoidable"]
    cells[0]["result"]["envs"]["unavoidable"] = _env(1.0, -7.0)
    (study,) = aggregate.group_studies(aggregate.read_cells(write_batch(tmp_path / "b", cells)).ok)
    assert study.summaries[True]["paper"]
    cells[0]["key"]["tests"] = ["unavoidable", *ENVS[1:]]
    (study,) = aggregate.group_studies(aggregate.read_cells(write_batch(tmp_path / "c", cells)).ok)
    assert not study.summaries[True]["paper"]


def test_one_seed_uses_the_episode_ci(tmp_path):
    out = write_batch(tmp_path / "b", [_cell("U(1,4)", 0, True, 0.1)])
    (study,) = aggregate.group_studies(aggregate.read_cells(out).ok)
    _, rows = tables.table2_rows(study.summaries[True])
    assert rows[0][1].startswith("[0.100 ± 0.010, -3.00 ± 0.05]")


def test_report_files_figures_and_failed_cells(batch):
    readme = write_report(batch)
    assert readme == batch / "report" / "README.md"
    text = readme.read_text()
    assert "U_1_5_-0-1" in text and "RuntimeError: boom" in text and "`never-ran`" in text
    assert "15 ok, 1 failed, 1 not run" in text
    for name in ("table1", "table2", "table3", "table2_no_e"):
        assert (batch / "report" / "box-pushing" / f"{name}.md").stat().st_size > 0
    for name in ("table1", "table2", "table3"):
        assert (batch / "report" / "box-pushing" / f"{name}.csv").read_text().startswith("agent,")
    for png in ("table1.png", "table2.png"):
        data = (batch / "report" / "box-pushing" / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
        assert f"](box-pushing/{png})" in text
    assert not (batch / "report" / "box-pushing" / "heatmaps.png").exists()  # no run dirs here
    assert "### Table III (box-pushing)" in text and "### Findings (box-pushing)" in text
    doc = json.loads((batch / "report" / "summary.json").read_text())
    assert doc["failed"] == ["U_1_5_-0-1"] and "table3" in doc["studies"]["box-pushing"]


def test_not_the_papers_setting_hides_paper_numbers(tmp_path):
    c = _cell("U(1,4)", 0, True, 0.1)
    c["key"]["human"]["eps"] = 0.3
    (study,) = aggregate.group_studies(aggregate.read_cells(write_batch(tmp_path / "b", [c])).ok)
    _, rows = tables.table2_rows(study.summaries[True])
    assert "(" not in rows[0][1]


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (lambda p: None, "no such directory"),
        (lambda p: p.mkdir(), "not a batch directory"),
        (lambda p: write_batch(p, []), "no cells"),
        (lambda p: (p.mkdir(), (p / "sweep.json").write_text('{"format": 9}')), "unsupported batch format"),
    ],
)
def test_bad_dirs_are_input_errors(tmp_path, setup, message):
    target = tmp_path / "x"
    setup(target)
    with pytest.raises(InputError, match=message):
        write_report(target)


def test_report_cli_bad_dir_exits_2(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "av_clpf", "report", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and "no such directory" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_batch_then_report_end_to_end(tmp_path):
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(
        "seeds = [0, 1]\nepisodes = 200\nexploration = [true, false]\nepochs = 1\n"
        '[[scenarios]]\ndomain = "box-pushing"\ntests = ["test1"]\nagents = ["ignorant", "reactive"]\n'
    )
    out = tmp_path / "out"
    run = [sys.executable, "-m", "av_clpf"]
    p = subprocess.run([*run, "batch", str(sweep), "--out", str(out), "--workers", "1"],
                       capture_output=True, text=True, timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr
    p = subprocess.run([*run, "report", str(out)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    text = (out / "report" / "README.md").read_text()
    assert "Seeds: 2 (0, 1)" in text and "### Table III (box-pushing)" in text
    assert (out / "report" / "box-pushing" / "heatmaps.png").stat().st_size > 5000


def test_bench_e2e_tiny(monkeypatch):
    import av_clpf.scenarios
    from av_clpf.experiments import bench

    # Two of the bundled AV networks, a small and a large one, stand in for all of them: the
    # largest is still picked by its state count, and solved once, not 1 + 3 times on 52k states.
    real = av_clpf.scenarios.bundled
    two = lambda domain: ["crossing", "transfer-train"] if domain == "av" else real(domain)  # noqa: E731
    monkeypatch.setattr(av_clpf.scenarios, "bundled", two)
    result = bench.run_e2e_bench(
        domains=("box-pushing",),
        epochs=1,
        episodes=500,
        train_config=bench.tiny_train_config(),
        repeats=1,
        cells=False,  # the per-phase cell profile: tests/test_bench.py
    )
    bp = result["domains"]["box-pushing"]
    assert bp["train_seconds_per_epoch"] > 0 and set(bp["eval_seconds_per_10k"]) == set(ENVS)
    assert all(v > 0 for v in bp["eval_seconds_per_10k"].values())
    net = result["network"]
    assert set(net["states"]) == {"crossing", "transfer-train"} and net["scenario"] == "transfer-train"
    assert net["states"][net["scenario"]] == max(net["states"].values()) and net["solve_seconds"] > 0
    assert "box-pushing" in bench.format_e2e_bench(result) and "largest AV network" in bench.format_e2e_bench(
        result
    )


def test_missing_paper_row_is_a_dash(batch):
    (study,) = aggregate.group_studies(aggregate.read_cells(batch).ok)
    s = json.loads(json.dumps(study.summaries[True]))
    s["domain"] = "av"
    s["agents"] = {"tN(4,0.5)": s["agents"]["U(1,4)"]}
    _, rows = tables.table2_rows(s)
    assert all(cell.endswith("(—)") for cell in rows[0][1:])


class _Sealed(dict):
    """A test env's metrics that must not be read."""

    def __getitem__(self, key):
        raise AssertionError(f"best proactive read a test env ({key})")

    get = __getitem__


def test_best_proactive_never_reads_a_test_env():
    from av_clpf.experiments.reporting.findings import best_proactive

    def summary(sealed: bool) -> dict:
        agents = {}
        for agent, f1 in (("reactive", 0.99), ("U(1,4)", 0.8), ("tN(3,0.25)", 0.9), ("oracle", 1.0)):
            envs = {"train": {**_env(0.1, -3.0, 0.95), "c_f1": f1}}
            for t in ENVS[1:]:
                # Test numbers favour U(1,4): they must not matter.
                test = {**_env(0.0 if agent == "U(1,4)" else 1.0, -3.0, 1.0 if agent == "U(1,4)" else 0.5)}
                envs[t] = _Sealed(test) if sealed else test
            agents[agent] = {"envs": envs, "epochs": []}
        return {"domain": "box-pushing", "train_env": "train", "test_envs": ENVS[1:], "agents": agents}

    assert best_proactive(summary(sealed=True)) == "tN(3,0.25)"  # the best train C F1, reactive aside
    assert best_proactive(summary(sealed=False)) == "tN(3,0.25)"


def test_horizon_posterior_table_and_budget_curves(tmp_path):
    cells = []
    for k in (5, 25):
        for explore in (True, False):
            for seed in (0, 1):
                c = _cell("U(1,4)", seed, explore, 0.1)
                c["id"] += f"-k{k}"
                c["key"]["supervised"] = k
                for e in c["result"]["epochs"]:
                    e["interventions"] = k * (2 if explore else 1)
                    e["horizon_posterior"] = {"3": 0.9, "4": 0.1}
                for env in ENVS:
                    c["result"]["envs"][env]["c_f1"] = (0.9 if explore else 0.6) + 0.01 * seed + 0.001 * k
                cells.append(c)
    studies = aggregate.group_studies(cells)
    assert len(studies) == 2  # one study per budget
    summary = studies[0].summaries[True]
    assert summary["agents"]["U(1,4)"]["horizon_posterior"] == {"3": 0.9, "4": 0.1}
    header, rows = tables.horizon_rows(summary)
    assert header == ["agent", "h=3", "h=4", "mode"] and rows == [["U(1,4)", "0.900", "0.100", "h=3"]]
    (curve,) = aggregate.budget_curves(studies)
    with_e = curve["agents"]["U(1,4)"]["with_e"]
    assert [p["supervised"] for p in with_e] == [5, 25]
    assert with_e[0]["interventions"] == 3 * 5 * 2  # summed over the 3 epochs
    assert with_e[0]["f1"] == pytest.approx(0.9 + 0.005 + 0.005)
    assert curve["agents"]["U(1,4)"]["without_e"][1]["f1"] == pytest.approx(0.6 + 0.005 + 0.025)
    # E's effect paired by seed: C F1 0.9 + ... against 0.6 + ... on the same seed, +0.3 each
    effect = curve["agents"]["U(1,4)"]["effect"]
    assert [e["supervised"] for e in effect] == [5, 25] and effect[0]["n"] == 2
    assert effect[0]["f1"]["mean"] == pytest.approx(0.3) and effect[0]["f1"]["separated"]
    assert with_e[0]["worst_seed"] == 0 and with_e[0]["worst_f1"] == pytest.approx(0.905)
    _, rows = tables.budget_effect_rows(curve)
    assert rows[0][:4] == ["U(1,4)", "5", "2", "+30.0 ± 0.0 *"]
    assert rows[0][5] == "90.5 (seed 0)"
    from av_clpf.experiments.reporting import figures

    assert figures.plot_budget(curve, tmp_path / "budget.png").stat().st_size > 0


NAME_COLUMNS = {"agent", "env", "metric"}
"""The only columns of a tidy CSV that hold names; every other one is numeric (or bool)."""


def test_every_report_csv_is_tidy_with_numeric_columns(batch):
    import pandas as pd

    write_report(batch)
    folder = batch / "report" / "box-pushing"
    csvs = sorted(folder.glob("*.csv"))
    assert {p.stem for p in csvs} == {"table1", "table2", "table2_no_e", "table3"}
    for path in csvs:
        df = pd.read_csv(path)
        for column in df.columns:
            numeric = pd.api.types.is_numeric_dtype(df[column])
            assert numeric != (column in NAME_COLUMNS), f"{path.name}: {column} is {df[column].dtype}"
        assert not df.duplicated(
            subset=[c for c in df.columns if c not in ("value", "ci95", "episodes")]
        ).any()
    t2 = pd.read_csv(folder / "table2.csv")
    # 3 agents x 4 envs x 4 metrics (no min_violations in these cells): 3 seed rows + 1 aggregate each
    assert len(t2) == 3 * 4 * 4 * (3 + 1)
    row = t2[(t2.agent == "reactive") & (t2.env == "train") & (t2.metric == "violations")]
    seeds, agg = row[row.seed.notna()], row[row.seed.isna()].iloc[0]
    assert sorted(seeds.seed) == [0, 1, 2] and list(seeds.value) == pytest.approx([0.5, 0.6, 0.7])
    assert list(seeds.ci95) == [0.01] * 3 and list(seeds.episodes) == [100] * 3  # CI over episodes
    assert agg.value == pytest.approx(0.6) and agg.n_seeds == 3
    assert agg.ci95 == pytest.approx(T975_2 * 0.1 / math.sqrt(3))  # t CI over the seeds
    assert agg.paper == pytest.approx(paper.TABLE2["box-pushing"]["reactive"][0][0])
    t1 = pd.read_csv(folder / "table1.csv")
    acc = t1[(t1.agent == "U(1,4)") & (t1.metric == "i_acc") & (t1.epoch == 1) & t1.seed.isna()].iloc[0]
    assert acc.value == pytest.approx(0.51) and acc.paper == pytest.approx(0.63)  # the paper's 63.0 %
    t3 = pd.read_csv(folder / "table3.csv")
    pct = t3[(t3.agent == "reactive") & (t3.env == "train") & (t3.metric == "pct_decrease")]
    by_seed = [
        100 * ((1.0 + v) - (0.5 + v)) / (1.0 + v) for v in (0.0, 0.1, 0.2)
    ]  # 100 (v_noE - v_E) / v_noE
    assert list(pct[pct.seed.notna()].value) == pytest.approx(by_seed)
    assert pct[pct.seed.isna()].value.iloc[0] == pytest.approx(sum(by_seed) / 3)


def test_a_study_directory_writes_seed_rows_only(tmp_path):
    from av_clpf.experiments.reporting import tidy

    s = {"domain": "av", "train_env": "train", "test_envs": ["test1"], "seed": 4, "paper": False}
    entry = {"epochs": _epochs(2, 0.8), "envs": {e: _env(0.2, -10.0) for e in ("train", "test1")}}
    csvs = tidy.study_csvs(s, {"reactive": {4: entry}}, over_seeds=False)
    lines = csvs["table2"].splitlines()
    assert lines[0] == ",".join(tidy.TABLE2_COLUMNS)
    assert lines[1] == "reactive,train,violations,4,0.2,0.01,1,100,"  # no paper number off its setting
    assert len(lines) == 1 + 2 * 4 and all(",4," in line for line in lines[1:])


def _worlds(v_world: float, v_model: float) -> dict:
    side = lambda v: {**_env(v, -20.0), "c1": v / 2, "c2": v / 2, "collisions": 0.0, "at_fault": 0.0}  # noqa: E731
    return {w: {"world": side(v_world), "model": side(v_model)} for w in ("highway-env", "sumo")}


def test_table2_in_the_worlds_and_the_fidelity_table(tmp_path):
    import pandas as pd

    cells = []
    for seed in (0, 1):
        for agent, v_world, v_model in (("ignorant", 2.0, 1.0), ("reactive", 0.2 + 0.1 * seed, 0.25)):
            c = _cell(agent, seed, True, v_world)
            for env in ENVS:
                c["result"]["envs"][env]["worlds"] = _worlds(v_world, v_model)
            cells.append(c)
    out = write_batch(tmp_path / "batch", cells)
    write_report(out)
    folder = out / "report" / "box-pushing"
    md = (folder / "table2_worlds.md").read_text()
    assert "highway-env 0.250 ± " in md and "[0.250]" in md  # reactive: mean of 0.2, 0.3; its model
    fidelity = (folder / "fidelity.md").read_text()
    # ignorant: model 1.0 against world 2.0 misses max(0.1, 25 % of 2.0); reactive agrees
    rows = [r for r in fidelity.splitlines() if r.startswith("| train |")]
    assert rows[0].startswith("| train | ignorant | 1.000 / 2.000") and rows[0].endswith("| no |")
    assert rows[1].startswith("| train | reactive | 0.250 / 0.250") and rows[1].endswith("| yes |")
    df = pd.read_csv(folder / "table2_worlds.csv")
    assert set(df.world) == {"highway-env", "sumo"} and set(df.source) == {"world", "model"}
    agg = df[(df.agent == "reactive") & (df.env == "test1") & (df.world == "sumo") & (df.source == "world")]
    agg = agg[(agg.metric == "violations") & agg.seed.isna()].iloc[0]
    assert agg.value == pytest.approx(0.25) and agg.n_seeds == 2
    assert tables.agrees(0.0, 0.1) and not tables.agrees(0.0, 0.11) and tables.agrees(1.5, 2.0)
