"""Tables I and II laid out like the paper's, our numbers beside the paper's, in Markdown and CSV."""

from __future__ import annotations

import csv
import io
import math

from av_clpf.reporting import paper


def _pct(x: float | None) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _paper(x: float | None) -> str:
    return "—" if x is None else f"{x:g}"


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
        ref = paper.TABLE1.get(domain, {}).get(agent)
        for label, key, idx in (("I Acc", "i_acc", 0), ("C Acc", "c_acc", 1)):
            cells = []
            for e in epochs:
                m = _epoch(entry, e)
                ours = _pct(m[key]) if m else "—"
                p = None
                if ref and e in paper.TABLE1_EPOCHS[domain]:
                    p = ref[idx][paper.TABLE1_EPOCHS[domain].index(e)]
                cells.append(f"{ours} ({_paper(p)})" if ref else ours)
            for i, t in enumerate(tests):
                if key == "c_acc":
                    ours = _pct(entry["envs"][t]["c_acc"])
                    cells.append(f"{ours} ({_paper(ref[2][i])})" if ref and i < 3 else ours)
                else:
                    cells.append("")
            rows.append([agent, label] + cells)
        rows.append(
            [agent, "I AUC (true)"]
            + [_auc_pair(_epoch(entry, e) or {}) for e in epochs]
            + [""] * len(tests)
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
    return header, rows


def table2_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """Table II: [violations, nominal reward] per episode, 95% CIs, paper's numbers beside."""
    domain = summary["domain"]
    envs = [summary["train_env"], *summary["test_envs"]]
    header = ["agent"] + envs
    rows = []
    for agent, entry in summary["agents"].items():
        ref = paper.TABLE2.get(domain, {}).get(agent)
        cells = []
        for i, env in enumerate(envs):
            m = entry["envs"][env]
            ours = (
                f"[{m['violations']:.3f} ± {m['violations_ci95']:.3f}, "
                f"{m['reward']:.2f} ± {m['reward_ci95']:.2f}]"
            )
            if ref and i < 4 and ref[i] is not None:
                ours += f" ([{ref[i][0]:g}, {ref[i][1]:g}])"
            cells.append(ours)
        rows.append([agent] + cells)
    return header, rows


def markdown(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def csv_text(header: list[str], rows: list[list[str]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def table1_markdown(summary: dict) -> str:
    header, rows = table1_rows(summary)
    return (
        f"# Table I ({summary['domain']}): ours (paper), in percent\n\n"
        f"I Acc and C Acc after epoch E_i on `{summary['train_env']}`, C Acc on each test env. "
        "`I AUC (true)`: our intervention model's AUC and, in brackets, the AUC of the simulated "
        "human's true intervention probabilities on the same data (the best reachable). "
        "`C F1` from constraint precision and recall.\n\n" + markdown(header, rows)
    )


def table2_markdown(summary: dict) -> str:
    header, rows = table2_rows(summary)
    return (
        f"# Table II ({summary['domain']}): [violations, nominal reward] per episode\n\n"
        f"Ours: mean ± 95% CI over {summary['episodes']} randomized episodes per env; "
        "the paper's in brackets.\n\n" + markdown(header, rows)
    )
