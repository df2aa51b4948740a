"""The domain registry: one home for each domain's study settings, one loader, one state decoder.

Every command, the sweep parser, the reproduction and the report read a domain's bundled
scenarios, the simulated human's true horizon, the training epochs, the paper's agents and the
agent a person supervises from :data:`DOMAINS` (never from constants of their own).
:func:`state_decoder` turns state indices into each domain's state tuple (feedback logs, the
supervision window). The domains themselves are imported lazily, so the core never depends on
them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from av_clpf.core.config import HumanConfig
from av_clpf.core.domain import Environment
from av_clpf.core.priors import parse_prior
from av_clpf.errors import InputError
from gridworld.box_pushing import TRUE_HORIZON as BOX_PUSHING_HORIZON
from gridworld.box_pushing import GridMeta

if TYPE_CHECKING:
    from av_clpf.core.feedback_log import Decoder

EVAL_EPISODES = 10_000
"""Evaluation episodes per environment, as in Table II (every domain) [episodes]."""


@dataclass(frozen=True)
class DomainSpec:
    """What the paper's experiments use in one domain (Section VI)."""

    name: str
    """``box-pushing`` or ``av``, as in :data:`av_clpf.scenarios.DOMAINS`."""
    train: str
    """The bundled training scenario."""
    tests: tuple[str, ...]
    """The bundled test scenarios of the paper's tables."""
    arrival_tests: tuple[str, ...]
    """Test scenarios that ``reproduce`` and the paper sweep add after the paper's (issue 10): goals
    reachable only across constraints (a rug band) or through one bottleneck junction."""
    true_horizon: int
    """The simulated human's true horizon h in the paper's experiments (Section VI-B) [pairs]."""
    epochs: int
    """Training epochs, as in Table I [Algorithm 1 iterations]."""
    agents: tuple[str, ...]
    """The agents of Tables I and II (``av_clpf.core.agents`` keys), plus ``oracle``."""
    supervised_agent: str
    """The learner a person supervises by default (``av-clpf supervise``): a proactive agent of
    the paper's tables."""

    @property
    def horizon(self) -> str:
        """The true horizon as a prior string, ``H=k`` (eq. 5)."""
        return f"H={self.true_horizon}"

    def human(self) -> HumanConfig:
        """The paper's simulated human in this domain: eps 0.1, beta 1, the true horizon."""
        return HumanConfig(horizon=self.horizon)


DOMAINS = {
    "box-pushing": DomainSpec(
        name="box-pushing",
        train="train",
        tests=("test1", "test2", "test3"),
        arrival_tests=("unavoidable",),
        true_horizon=BOX_PUSHING_HORIZON,
        epochs=10,
        agents=("ignorant", "reactive", "U(1,4)", "U(1,5)", "U(1,6)", "tN(3,1.0)", "tN(3,0.25)", "oracle"),
        supervised_agent="U(1,4)",
    ),
    "av": DomainSpec(
        name="av",
        train="train",
        tests=("test1", "test2", "test3"),
        arrival_tests=("bottleneck",),
        true_horizon=4,
        epochs=20,
        agents=("ignorant", "reactive", "U(1,4)", "U(1,5)", "U(1,6)", "tN(3.5,2.5)", "tN(4,0.5)", "oracle"),
        supervised_agent="tN(4,0.5)",
    ),
}
"""The registry, keyed by domain name."""


def spec(domain: str) -> DomainSpec:
    """The :class:`DomainSpec` of ``domain``; InputError for an unknown domain."""
    try:
        return DOMAINS[domain]
    except KeyError:
        raise InputError(f"unknown domain {domain!r}; expected one of {', '.join(DOMAINS)}") from None


def load_environment(domain: str, scenario: str, *, human: HumanConfig | None = None) -> Environment:
    """Load a bundled scenario name or a file path of ``domain``.

    The human's (largest) horizon matters for box-pushing, where the human relocates the robot
    to a cell from which no violation is possible within that horizon.
    """
    d = spec(domain)
    if domain == "box-pushing":
        import gridworld

        h = d.true_horizon if human is None else parse_prior(human.horizon).h_max
        return gridworld.load_environment(scenario, human_horizon=h)
    from av_clpf import road

    return road.load_environment(scenario)


def state_decoder(env: Environment) -> Decoder:
    """The decoder of ``env``'s states (feedback logs, the supervision window), from ``env.meta``.

    Box-pushing: ``x, y, x_g, y_g, rug`` (Section VI-A-1's ``<x, y, x_g, y_g, phi>``); AV: the
    paper's ``(id, o, pr, s, x, theta)`` with the goal and the approach (``AVMeta.paper_state``).
    """
    meta = env.meta
    if isinstance(meta, GridMeta):
        rug = meta.grid.rug

        def decode_box(states: np.ndarray) -> dict[str, np.ndarray]:
            s = np.asarray(states, np.int64)
            x, y = meta.x[s], meta.y[s]
            return {"x": x, "y": y, "x_g": meta.x_g[s], "y_g": meta.y_g[s], "rug": rug[y, x].astype(np.int64)}

        return decode_box
    from av_clpf.road.metadata import AVMeta

    if isinstance(meta, AVMeta):
        paper_state = meta.paper_state

        def decode_av(states: np.ndarray) -> dict[str, np.ndarray]:
            return {k: np.asarray(v, np.int64) for k, v in paper_state(np.asarray(states, np.int64)).items()}

        return decode_av
    raise InputError(f"{env.name}: not a box-pushing or AV environment (no state decoder)")
