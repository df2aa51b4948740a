"""One entry point from (domain, scenario) to a core :class:`~av_clpf.core.domain.Environment`.

The domains are imported lazily, so the core never depends on them.
"""

from __future__ import annotations

from av_clpf.core.config import HumanConfig
from av_clpf.core.domain import Environment
from av_clpf.core.priors import parse_prior
from av_clpf.scenarios import check_domain

DEFAULTS = {
    "box-pushing": {"train": "train", "tests": ("test1", "test2", "test3")},
    "av": {"train": "train", "tests": ("test1", "test2", "test3")},
}
"""The bundled training scenario and test scenarios of each domain."""

TRUE_HORIZON = {"box-pushing": 3, "av": 4}
"""The simulated human's true horizon in the paper's experiments (Section VI-B) [pairs]."""


def load_environment(domain: str, scenario: str, *, human: HumanConfig | None = None) -> Environment:
    """Load a bundled scenario name or a file path of ``domain``.

    The human's (largest) horizon matters for box-pushing, where the human relocates the robot
    to a cell from which no violation is possible within that horizon.
    """
    check_domain(domain)
    if domain == "box-pushing":
        import gridworld

        h = TRUE_HORIZON[domain] if human is None else parse_prior(human.horizon).h_max
        return gridworld.load_environment(scenario, human_horizon=h)
    from av_clpf import road

    return road.load_environment(scenario)


def state_decoder(env: Environment):
    """states [n] -> the domain's state tuple as named int arrays (feedback logs, the window).

    Box-pushing: ``x, y, x_g, y_g, rug`` (Section VI-A-1's ``<x, y, x_g, y_g, phi>``); AV: the
    paper's ``(id, o, pr, s, x, theta)`` with the goal and the approach (``paper_state``).
    """
    import numpy as np

    info = env.info
    if "paper_state" in info:
        paper_state = info["paper_state"]

        def decode_av(states: np.ndarray) -> dict[str, np.ndarray]:
            return {k: np.asarray(v, np.int64) for k, v in paper_state(np.asarray(states, np.int64)).items()}

        return decode_av
    rug = info["grid"].rug

    def decode_box(states: np.ndarray) -> dict[str, np.ndarray]:
        s = np.asarray(states, np.int64)
        x, y = info["x"][s], info["y"][s]
        return {
            "x": x,
            "y": y,
            "x_g": info["x_g"][s],
            "y_g": info["y_g"][s],
            "rug": rug[y, x].astype(np.int64),
        }

    return decode_box
