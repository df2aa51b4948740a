"""A trained run deployed on an environment: what ``evaluate``, ``render``, ``sumo-eval`` and
``fidelity`` play, and the evaluation stream every agent of a study shares.

C-hat is read as :class:`~av_clpf.core.config.DeployConfig` says (eq. 15's vote by default), and
the deployment policy is the lexicographic one of Section V-D
(:func:`~av_clpf.core.deployment.deployment_policy`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from av_clpf.core.config import DeployConfig
from av_clpf.core.deployment import deployment_policy
from av_clpf.core.domain import Environment
from av_clpf.core.ensemble import ConstraintEnsemble
from av_clpf.core.training import predict_constraints
from av_clpf.experiments.domains import load_environment
from av_clpf.experiments.runs import RunSpec, load_run
from av_clpf.streams import Stream, stream


def env_rng(seed: int, env_name: str) -> np.random.Generator:
    """The evaluation stream of one environment: the same episodes for every agent."""
    return stream(seed, Stream.EVALUATION, zlib.crc32(env_name.encode()))


def agent_constraints(
    agent: str, ensemble: ConstraintEnsemble | None, env: Environment, deploy: DeployConfig | None = None
) -> np.ndarray | None:
    """What the agent deploys with: C-hat (read as ``deploy`` says, default eq. 15's vote), the
    true C (oracle) or nothing (ignorant)."""
    if agent == "oracle":
        return env.constraints.astype(np.float64)
    return predict_constraints(ensemble, env, deploy=deploy)


@dataclass(frozen=True)
class Deployment:
    """A trained run deployed on one scenario of its domain (what render, sumo-eval, fidelity play)."""

    spec: RunSpec
    ensemble: ConstraintEnsemble | None
    env: Environment
    c_hat: np.ndarray | None
    """C-hat [S, A] the agent deploys with (None: ignorant)."""
    policy: np.ndarray
    """The lexicographic deployment policy pi [S] (Section V-D)."""


def check_scenario(domain: str, scenario: str, run_dir: Path) -> None:
    """The scenario must belong to the run's domain; name a mismatch in one line (InputError)."""
    from av_clpf.errors import InputError
    from av_clpf.scenarios import DOMAINS, resolve

    try:
        resolve(domain, scenario)
    except InputError as err:
        for other in DOMAINS:
            if other == domain:
                continue
            try:
                resolve(other, scenario)
            except InputError:
                continue
            raise InputError(
                f"{scenario}: a scenario of the {other} domain, but {run_dir} is a run of the {domain} domain"
            ) from None
        raise err from None


def load_deployment(run_dir: Path, scenario: str | None = None, *, domain: str | None = None) -> Deployment:
    """Load a run and deploy it on ``scenario`` (default: its training scenario).

    Raises InputError for a missing or foreign run directory, a run of another domain than
    ``domain`` (if given), or a scenario of the other domain.
    """
    from av_clpf.errors import InputError

    spec, ensemble, _ = load_run(Path(run_dir))
    if domain is not None and spec.domain != domain:
        raise InputError(f"{run_dir}: a {spec.domain} run; this command needs a {domain} run")
    name = scenario or spec.scenario
    check_scenario(spec.domain, name, Path(run_dir))
    env = load_environment(spec.domain, name, human=spec.human)
    return deploy(spec, ensemble, env)


def deploy(spec: RunSpec, ensemble: ConstraintEnsemble | None, env: Environment) -> Deployment:
    """A run deployed on an environment of its domain (its own, a test network, or a network's
    model calibrated from another world): C-hat predicted there, eq. 15's policy solved there."""
    c_hat = agent_constraints(spec.agent, ensemble, env, spec.deploy)
    return Deployment(spec, ensemble, env, c_hat, deployment_policy(env.mdp, c_hat, spec.deploy))


__all__ = ["Deployment", "agent_constraints", "check_scenario", "deploy", "env_rng", "load_deployment"]
