"""Run directories: a trained agent on disk.

    RUN_DIR/config.json    what was trained: domain, scenario, agent, seed, all configs
    RUN_DIR/models.pt      the ensemble's weights (learning agents only)
    RUN_DIR/metrics.json   per-epoch metrics (Table I) and, for a learner, ``diagnostic``:
                           whether its model is supported by its own feedback
                           (:func:`~av_clpf.core.metrics.fit_diagnostic`); written last, so its
                           presence means the run is complete

Every file is written atomically (:mod:`av_clpf.files`).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from av_clpf.core.agents import agent_prior
from av_clpf.core.config import DeployConfig, HumanConfig, TrainConfig, from_dict, to_dict
from av_clpf.core.ensemble import ConstraintEnsemble
from av_clpf.core.metrics import fit_diagnostic
from av_clpf.core.training import TrainResult
from av_clpf.errors import InputError
from av_clpf.files import check_writable, file_mode, write_json

FORMAT = 1


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines a training run."""

    domain: str
    scenario: str
    agent: str
    seed: int
    human: HumanConfig
    train: TrainConfig
    deploy: DeployConfig

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "domain": self.domain,
            "scenario": self.scenario,
            "agent": self.agent,
            "seed": self.seed,
            "human": to_dict(self.human),
            "train": to_dict(self.train),
            "deploy": to_dict(self.deploy),
        }

    @staticmethod
    def from_dict(d: dict) -> RunSpec:
        return RunSpec(
            domain=d["domain"],
            scenario=d["scenario"],
            agent=d["agent"],
            seed=int(d["seed"]),
            human=from_dict(HumanConfig, d["human"]),
            train=from_dict(TrainConfig, d["train"]),
            deploy=from_dict(DeployConfig, d["deploy"]),
        )


def save_run(run_dir: Path, spec: RunSpec, result: TrainResult) -> None:
    run_dir = check_writable(run_dir)
    write_json(run_dir / "config.json", spec.to_dict())
    if result.ensemble is not None:
        fd, tmp = tempfile.mkstemp(dir=run_dir, prefix=".models.pt.", suffix=".tmp")
        os.close(fd)
        torch.save(result.ensemble.state_dict(), tmp)
        os.chmod(tmp, file_mode())
        os.replace(tmp, run_dir / "models.pt")
    metrics: dict = {"agent": spec.agent, "epochs": result.epochs}
    if result.ensemble is not None:  # is the final model supported by the run's own feedback?
        metrics["diagnostic"] = fit_diagnostic(result.epochs)
    write_json(run_dir / "metrics.json", metrics)


def is_complete(run_dir: Path, spec: RunSpec | None = None) -> bool:
    """A finished run (of ``spec``, if given)."""
    run_dir = Path(run_dir)
    if not (run_dir / "metrics.json").is_file() or not (run_dir / "config.json").is_file():
        return False
    if spec is None:
        return True
    try:
        return json.loads((run_dir / "config.json").read_text()) == json.loads(json.dumps(spec.to_dict()))
    except (OSError, ValueError):
        return False


def load_run(run_dir: Path) -> tuple[RunSpec, ConstraintEnsemble | None, list[dict]]:
    """(spec, ensemble or None for baselines, per-epoch metrics); InputError if not a run."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run directory")
    if not is_complete(run_dir):
        raise InputError(f"{run_dir}: not a complete av-clpf run (config.json and metrics.json missing)")
    try:
        spec = RunSpec.from_dict(json.loads((run_dir / "config.json").read_text()))
        epochs = json.loads((run_dir / "metrics.json").read_text())["epochs"]
    except (ValueError, KeyError, TypeError) as err:
        raise InputError(f"{run_dir}: unreadable run files ({err})") from None
    prior = agent_prior(spec.agent)
    if prior is None:
        return spec, None, epochs
    models = run_dir / "models.pt"
    if not models.is_file():
        raise InputError(f"{run_dir}: models.pt is missing")
    state = torch.load(models, map_location="cpu", weights_only=True)
    ens = ConstraintEnsemble(
        prior, spec.train.learner, int(state["feature_dim"]), torch.Generator().manual_seed(0)
    )
    ens.load_state_dict(state)
    ens.horizons = np.asarray(state["horizons"], dtype=np.int64)
    return spec, ens, epochs
