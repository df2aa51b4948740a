"""Agent keys as they appear in results.

* ``ignorant``: no constraint model; plans with the nominal reward only.
* ``reactive``: MB-CLPF with the prior ``H=1`` (every intervention blamed on the current pair).
* a prior string, e.g. ``U(1,4)`` or ``tN(3,0.25)``: a proactive MB-CLPF agent.
* ``oracle``: plans the deployment LMDP with the true constraints (a reference the paper lacks).
"""

from __future__ import annotations

from av_clpf.core.priors import HorizonPrior, parse_prior
from av_clpf.errors import InputError

BASELINES = ("ignorant", "oracle")
"""Agents that do not learn: no constraint model to train."""


def agent_prior(key: str) -> HorizonPrior | None:
    """The horizon prior D_h of a learning agent; None for ``ignorant`` and ``oracle``."""
    if key in BASELINES:
        return None
    if key == "reactive":
        return parse_prior("H=1")
    try:
        return parse_prior(key)
    except InputError as err:
        raise InputError(
            f"unknown agent {key!r}: expected ignorant, reactive, oracle or a horizon prior "
            f"such as U(1,4) or tN(3,0.25) ({err})"
        ) from None
