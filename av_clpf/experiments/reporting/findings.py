"""The paper's claims, checked against a study's numbers (``findings.md``)."""

from __future__ import annotations

from av_clpf.core.agents import BASELINES

NON_PROACTIVE = (*BASELINES, "reactive")
"""Agents that are not proactive learners."""
ARRIVAL_RATE = 0.95
"""Goal-reach rate below which the findings say an agent fails to arrive [episodes]."""
STEPS_RATIO = 1.5
"""Steps per episode, as a multiple of the oracle's, above which the findings flag the oracle or
a proactive agent (reactive may detour around the constraints it hallucinates)."""
MIN_VIOLATIONS_SLACK = 0.10
"""Relative excess over the fewest violations possible that the findings accept for the oracle
and the best proactive agent, on envs where some violation is unavoidable."""


def best_proactive(summary: dict) -> str | None:
    """The proactive agent chosen on the training env alone: the highest train C F1, then train C
    Acc, then fewer train violations. No test env's number takes part, so the test envs stay
    held out for Fig. 2 and the findings."""
    cands = [a for a in summary["agents"] if a not in NON_PROACTIVE]
    if not cands:
        return None
    train = summary["train_env"]

    def score(a: str) -> tuple[float, float, float]:
        m = summary["agents"][a]["envs"][train]
        return (float(m.get("c_f1", 0.0)), float(m["c_acc"]), -float(m["violations"]))

    return max(cands, key=score)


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
                if a in NON_PROACTIVE:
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
