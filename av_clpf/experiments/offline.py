"""``av-clpf train --feedback`` and ``--log-feedback``: Algorithm 1 from and into feedback logs.

``--feedback FILE ...`` replaces the simulated human with the logs
(:class:`~av_clpf.core.feedback_log.LogSource`): the same D, occupancy weights and ensemble,
with W_h built under each log's policy. ``--log-feedback`` keeps the simulated human and writes
what it did to ``RUN_DIR/feedback.jsonl`` in the same format. A run directory from either
works with ``evaluate``, ``render`` and the reports.
"""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

from av_clpf.core.config import HumanConfig, TrainConfig
from av_clpf.core.domain import Environment
from av_clpf.core.feedback_log import (
    LOG_NAME,
    FeedbackLogWriter,
    LogSource,
    log_simulated,
    read_logs,
    simulated_participant,
)
from av_clpf.core.training import SimulatedSource, collection_rng
from av_clpf.errors import InputError
from av_clpf.experiments.domains import state_decoder
from av_clpf.files import write_json

SOURCES_NAME = "feedback_sources.json"
"""What a run trained from logs learned from: each log's path, SHA-256, participant, epochs."""


def log_source(
    paths: list[Path],
    env: Environment,
    domain: str,
    human: HumanConfig,
    config: TrainConfig,
    epochs: int | None,
    out: Path,
) -> tuple[LogSource, TrainConfig]:
    """The logs at ``paths`` as a feedback source, and the training config they imply: as many
    epochs as the logs hold (or ``epochs``, if given and no more) and their episodes per epoch.
    What was learned from is written to ``out/feedback_sources.json``."""
    logs = read_logs([Path(f) for f in paths], env, domain, state_decoder(env))
    available = max(log.num_epochs for log in logs)
    epochs = available if epochs is None else epochs
    if epochs > available:
        raise InputError(f"--epochs {epochs}: the feedback logs hold {available} epoch(s)")
    episodes = max(len(ep.episodes) for log in logs for ep in log.epochs.values())
    write_json(
        Path(out) / SOURCES_NAME,
        [
            {
                "path": str(log.path.resolve()),
                "sha256": hashlib.sha256(log.path.read_bytes()[: log.valid_bytes]).hexdigest(),
                "participant": log.participant,
                "epochs": log.num_epochs,
                "decisions": log.records,
            }
            for log in logs
        ],
    )
    return LogSource(logs, env, human), replace(config, epochs=epochs, episodes_per_epoch=episodes)


def simulated_log_source(
    env: Environment, domain: str, human: HumanConfig, config: TrainConfig, seed: int, out: Path
) -> tuple[SimulatedSource, FeedbackLogWriter]:
    """The simulated human on the run's collection stream (``seed``), writing
    ``out/feedback.jsonl`` (a fresh one: an existing log is refused, as appending would mix two
    runs)."""
    path = Path(out) / LOG_NAME
    if path.exists() and path.stat().st_size:
        raise InputError(f"{path} exists; --log-feedback writes a new log (remove it or use another --out)")
    writer = FeedbackLogWriter(path, env, domain, state_decoder(env), simulated_participant(human))
    source = SimulatedSource(
        env, human, config.episodes_per_epoch, collection_rng(seed), log=log_simulated(writer, Path(out))
    )
    return source, writer
