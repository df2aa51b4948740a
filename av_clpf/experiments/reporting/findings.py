"""The paper's claims, checked against a study's numbers (``findings.md``)."""

from __future__ import annotations

import numpy as np

from av_clpf.core.agents import BASELINES

NON_PROACTIVE = (*BASELINES, "reactive")
"""Agents that are not proactive learners."""


def best_proactive(summary: dict) -> str | None:
    """The proactive agent with the highest mean test C Acc (ties: fewer test violations)."""
    cands = [a for a in summary["agents"] if a not in NON_PROACTIVE]
    if not cands:
        return None
    tests = summary["test_envs"] or [summary["train_env"]]

    def score(a: str) -> tuple[float, float]:
        envs = summary["agents"][a]["envs"]
        return (
            float(np.mean([envs[t]["c_acc"] for t in tests])),
            -float(np.mean([envs[t]["violations"] for t in tests])),
        )

    return max(cands, key=score)


def findings(summary: dict) -> list[tuple[str, bool]]:
    """The paper's finding, per test env, as (statement, holds) pairs computed from our numbers."""
    best = best_proactive(summary)
    agents = summary["agents"]
    out: list[tuple[str, bool]] = []
    if best is None or "reactive" not in agents:
        return out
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
                if a in NON_PROACTIVE:
                    continue
                rw = entry["envs"][t]["reward"]
                out.append(
                    (f"{t}: {a} reward {rw:.2f} within 10% of oracle {o:.2f}", abs(rw - o) <= 0.1 * abs(o))
                )
    return out
