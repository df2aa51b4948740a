"""Cells: one trained and evaluated agent of a sweep, and its file ``DIR/cells/<id>.json``.

A cell's key (domain, scenarios, agent, human, seed, exploration, epochs, supervised episodes,
learner, evaluation episodes, a digest of the default configs and, for AV, one of the AV model's
and the worlds' configs) fixes its computation: the numbers depend on the key only, never on the
executor, the worker count or the order. The cell id is a pure function of the key (a readable
slug and the first hex digits of the sha256 of the key's canonical JSON), so a rerun finds
finished cells by content, and a cell of a changed sweep cannot collide with an old one.

Cell file (``FORMAT`` 1)::

    {"format": 1, "id": ..., "key": {...}, "status": "ok" | "failed", "seconds": wall time,
     "result": {"epochs": [per-epoch metrics], "envs": {env_key: evaluation metrics},
                "diagnostic": {...} (learners), "deployments": {caution: {env_key: metrics}}
                (cells with cautions)} | null,
     "error": null | "ExceptionType: message", "traceback": null | "..."}

The parent process writes the cell's run directory ``DIR/runs/<id>/`` first and the cell file
last, each file atomically, so a cell file on disk means the whole cell is complete.
"""

from __future__ import annotations

import functools
import hashlib
import json
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from av_clpf.core.config import TrainConfig
from av_clpf.errors import InputError
from av_clpf.road.discretize import CALIBRATION_WORLDS

FORMAT = 1
"""Version of the cell file layout."""
ID_HEX = 10
"""Hex digits of the key's sha256 in a cell id."""
CELLS = "cells"
"""Subfolder of DIR that holds the cell files."""
RUNS = "runs"
"""Subfolder of DIR that holds the cells' run directories."""
SUPERVISED_EPISODES = TrainConfig.episodes_per_epoch
"""Supervised episodes per epoch when a sweep does not say (the paper's K)."""
LEARNERS = ("default", "paper")
"""Learner names a sweep may give."""
WORLDS = CALIBRATION_WORLDS
"""Continuous worlds an AV cell's deployment may also drive in (Table II in the worlds)."""
WORLD_EPISODES = 100
"""Episodes per env and world when a sweep with worlds does not say (the issue's 100, with 95 %
CIs) [episodes]."""
RUN_FILES = ("config.json", "models.pt", "metrics.json")
"""Files of a run directory (``av_clpf.experiments.runs``), copied in this order; metrics.json
marks completion."""


@dataclass(frozen=True)
class CellKey:
    """Everything that determines one cell's numbers."""

    domain: str
    """``box-pushing`` or ``av``."""
    train: str
    """Training scenario (bundled name or absolute path)."""
    tests: tuple[str, ...]
    """Test scenarios."""
    env_keys: tuple[str, ...]
    """Result keys of train and tests, in that order."""
    agent: str
    """Agent key (``av_clpf.core.agents``)."""
    eps: float
    """The human's observer noise eps (eq. 3) [probability]."""
    horizon: str
    """The human's true horizon, ``H=k`` or a prior string (eq. 5) [state-action pairs]."""
    beta: tuple[float, ...]
    """The human's intervention temperature(s) beta (eq. 5) [1/violation]."""
    seed: int
    """Training and evaluation seed."""
    exploration: bool
    """Train with the exploration bonus E (False: w_E = 0, Table III)."""
    epochs: int
    """Training epochs [Algorithm 1 iterations]."""
    episodes: int
    """Evaluation episodes per env [episodes]."""
    supervised: int = SUPERVISED_EPISODES
    """Supervised episodes per training epoch (K of Algorithm 1, the feedback budget) [episodes]."""
    learner: str = "default"
    """The learner: ``default`` (:class:`~av_clpf.core.config.LearnerConfig`) or ``paper`` (eqs.
    7-16 as the paper writes them, :meth:`~av_clpf.core.config.LearnerConfig.paper`)."""
    worlds: tuple[str, ...] = ()
    """Continuous worlds the deployment also drives in, each on the model calibrated from it."""
    world_episodes: int = 0
    """Episodes per env and world [episodes]."""
    cautions: tuple[str, ...] = ()
    """Further deployments of the agent by ``DeployConfig.caution`` (beside the default ``mean``),
    each evaluated on every env (the result's ``deployments``)."""

    def to_dict(self) -> dict:
        """The ``key`` of the cell file (world and caution keys only when the cell has them, so a
        key without them is what it was before they existed)."""
        worlds = {"worlds": list(self.worlds), "world_episodes": self.world_episodes} if self.worlds else {}
        if self.cautions:
            worlds["cautions"] = list(self.cautions)
        if self.domain == "av":
            worlds["model_defaults"] = _model_defaults(self.worlds)
            worlds["calibrations"] = _calibrations((self.train, *self.tests), self.worlds)
        return worlds | {
            "defaults": _current_defaults(),
            "domain": self.domain,
            "train": self.train,
            "tests": list(self.tests),
            "env_keys": list(self.env_keys),
            "agent": self.agent,
            "human": {"eps": self.eps, "horizon": self.horizon, "beta": list(self.beta)},
            "seed": self.seed,
            "exploration": self.exploration,
            "epochs": self.epochs,
            "episodes": self.episodes,
            "supervised": self.supervised,
            "learner": self.learner,
        }

    @staticmethod
    def from_dict(d: dict) -> CellKey:
        h = d["human"]
        return CellKey(
            domain=d["domain"],
            train=d["train"],
            tests=tuple(d["tests"]),
            env_keys=tuple(d["env_keys"]),
            agent=d["agent"],
            eps=float(h["eps"]),
            horizon=h["horizon"],
            beta=tuple(float(b) for b in h["beta"]),
            seed=int(d["seed"]),
            exploration=bool(d["exploration"]),
            epochs=int(d["epochs"]),
            episodes=int(d["episodes"]),
            supervised=int(d.get("supervised", SUPERVISED_EPISODES)),
            learner=str(d.get("learner", "default")),
            worlds=tuple(d.get("worlds", ())),
            world_episodes=int(d.get("world_episodes", 0)),
            cautions=tuple(d.get("cautions", ())),
        )

    @property
    def id(self) -> str:
        return cell_id(self.to_dict())

    @property
    def label(self) -> str:
        """Short human-readable description for progress lines."""
        h = self.horizon[2:] if self.horizon.startswith("H=") else self.horizon
        extra = "" if self.exploration else " no-E"
        if self.supervised != SUPERVISED_EPISODES:
            extra += f" K{self.supervised}"
        if self.learner != "default":
            extra += f" {self.learner}"
        if self.worlds:
            extra += " + " + ", ".join(self.worlds)
        if self.cautions:
            extra += " (+ " + ", ".join(self.cautions) + ")"
        return f"{self.domain} {self.agent} h{h}{extra} seed {self.seed}"


def defaults_digest(train: TrainConfig | None = None, deploy=None, human=None) -> str:
    """The first ``ID_HEX`` hex digits of sha256 of the default configs a cell runs with (the
    learner, the training MOMDP, the deployment and the human, :mod:`av_clpf.core.config`): part
    of every key, so a cell computed before a default changed is not taken for one after it
    (a rerun computes it anew). The arguments stand in for the defaults (tests)."""
    from av_clpf.core.config import DeployConfig, HumanConfig, to_dict

    configs = {
        "train": to_dict(train or TrainConfig()),
        "deploy": to_dict(deploy or DeployConfig()),
        "human": to_dict(human or HumanConfig()),
    }
    return hashlib.sha256(canonical_json(configs).encode()).hexdigest()[:ID_HEX]


@functools.cache
def _current_defaults() -> str:
    """:func:`defaults_digest` of this code's defaults, computed once per process (every key)."""
    return defaults_digest()


def model_defaults_digest(worlds: tuple[str, ...] = (), av=None) -> str:
    """The first ``ID_HEX`` hex digits of sha256 of the AV model's default configs
    (:class:`~av_clpf.road.discretize.AVConfig`, how calibration counts become rates) and of each
    world's in ``worlds``: part of every AV key, so that an AV cell computed before one of them
    changed (e.g. ``AVConfig.line_dwell``, a world's traffic) is not taken for one after it.
    ``av`` stands in for the AV default (tests)."""
    from av_clpf.core.config import to_dict
    from av_clpf.road.calibration import CalibrationConfig
    from av_clpf.road.discretize import AVConfig

    configs = {"av": to_dict(av or AVConfig()), "calibration": to_dict(CalibrationConfig())}
    if "highway-env" in worlds:
        from av_clpf.worlds.highway_world import HighwayWorldConfig

        configs["highway-env"] = to_dict(HighwayWorldConfig())
    if "sumo" in worlds:
        from av_clpf.worlds.sumo_loop import SumoLoopConfig

        configs["sumo"] = to_dict(SumoLoopConfig())
    return hashlib.sha256(canonical_json(configs).encode()).hexdigest()[:ID_HEX]


@functools.cache
def _model_defaults(worlds: tuple[str, ...]) -> str:
    """:func:`model_defaults_digest` of this code's defaults, once per process and worlds."""
    return model_defaults_digest(worlds)


@functools.cache
def _calibrations(envs: tuple[str, ...], worlds: tuple[str, ...]) -> str:
    """The first ``ID_HEX`` hex digits of sha256 of the calibration files an AV cell's envs load
    (:func:`~av_clpf.road.domain.calibration_file`: the training model's, and each world's in
    ``worlds``), by their bytes: part of every AV key, so that a cell computed before a bundled
    or cached calibration was re-made is not taken for one after it (session 29 re-made every
    bundled highway-env file and the cells kept their ids)."""
    from av_clpf.errors import InputError
    from av_clpf.road.domain import calibration_file

    parts = []
    for name in envs:
        for world in (None, *worlds):
            try:
                found = calibration_file(name, world)
            except (InputError, OSError):  # the cell fails with the loader's message when it runs
                parts.append("unresolved")
                continue
            parts.append(hashlib.sha256(found.read_bytes()).hexdigest() if found else "none")
    return hashlib.sha256(canonical_json(parts).encode()).hexdigest()[:ID_HEX]


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)


def cell_id(key: dict) -> str:
    """``domain_agent_hH[_noE]_sSEED_`` + the first ``ID_HEX`` hex digits of sha256(canonical key)."""
    from av_clpf.experiments.study import slug

    digest = hashlib.sha256(canonical_json(key).encode()).hexdigest()[:ID_HEX]
    h = key["human"]["horizon"]
    h = f"h{h[2:]}" if h.startswith("H=") else slug(h)
    no_e = "" if key["exploration"] else "_noE"
    return f"{key['domain']}_{slug(key['agent'])}_{h}{no_e}_s{key['seed']}_{digest}"


def run_spec(key: CellKey):
    """The :class:`~av_clpf.experiments.runs.RunSpec` a cell trains."""
    from av_clpf.core.config import DeployConfig, HumanConfig, LearnerConfig, TrainConfig
    from av_clpf.experiments.runs import RunSpec

    human = HumanConfig(eps=key.eps, horizon=key.horizon, beta=key.beta)
    base = TrainConfig()
    train = TrainConfig(
        epochs=key.epochs,
        episodes_per_epoch=key.supervised,
        w_exploration=base.w_exploration if key.exploration else 0.0,
        learner=LearnerConfig.paper() if key.learner == "paper" else LearnerConfig(),
    )
    return RunSpec(key.domain, key.train, key.agent, key.seed, human, train, DeployConfig())


def compute_cell(key: dict) -> dict:
    """Train and evaluate one cell (never raises on a failing cell).

    Returns ``{"cell": <cell dict>, "run": {file name: bytes}}``: the run directory's files
    travel with the result, so the caller (a local parent or a Ray driver) writes everything.
    """
    from av_clpf.experiments.study import Job, run_job

    t0 = time.perf_counter()
    ck = CellKey.from_dict(key)
    # the id of the key as sent: a worker that recomputed it could hash a calibration that the
    # batch itself has cached since the driver made the key
    cell: dict[str, Any] = {"format": FORMAT, "id": cell_id(key), "key": key}
    files: dict[str, bytes] = {}
    try:
        with tempfile.TemporaryDirectory(prefix="av-clpf-cell-") as tmp:
            run_dir = Path(tmp) / "run"
            job = Job(
                run_spec(ck),
                (ck.train, *ck.tests),
                ck.env_keys,
                ck.episodes,
                str(run_dir),
                cautions=ck.cautions,
                worlds=ck.worlds,
                world_episodes=ck.world_episodes,
            )
            result = run_job(job)
            for name in RUN_FILES:
                if (run_dir / name).is_file():
                    files[name] = (run_dir / name).read_bytes()
        cell.update(status="ok", result=result, error=None, traceback=None)
    except Exception as err:  # a failing cell is recorded, and the batch goes on
        cell.update(
            status="failed",
            result=None,
            error=one_line(err),
            traceback=traceback.format_exc(),
        )
        files = {}
    cell["seconds"] = time.perf_counter() - t0
    return {"cell": cell, "run": files}


def one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def failed_cell(key: dict, err: BaseException, seconds: float = 0.0, tb: str | None = None) -> dict:
    """A failed cell for an error outside the cell's own computation (a crashed worker)."""
    return {
        "format": FORMAT,
        "id": cell_id(key),
        "key": key,
        "status": "failed",
        "seconds": seconds,
        "result": None,
        "error": one_line(err),
        "traceback": tb or "".join(traceback.format_exception(err)),
    }


def cell_path(out: Path, cid: str) -> Path:
    return Path(out) / CELLS / f"{cid}.json"


def write_cell(out: Path, outcome: dict) -> Path:
    """Write a computed cell: its run directory (if any), then the cell file, each atomically."""
    from av_clpf.files import atomic_write, write_json

    cell = outcome["cell"]
    files = outcome.get("run") or {}
    if files:
        run_dir = Path(out) / RUNS / cell["id"]
        for name in RUN_FILES:
            if name in files:
                atomic_write(run_dir / name, files[name])
    path = cell_path(out, cell["id"])
    write_json(path, cell)
    return path


def read_cell(path: Path) -> dict:
    try:
        cell = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: unreadable cell file ({err})") from None
    if not isinstance(cell, dict) or cell.get("format") != FORMAT or "key" not in cell:
        raise InputError(f"{path}: not an av-clpf cell file (format {FORMAT})")
    return cell


def load_cells(out: Path) -> list[dict]:
    """The parsed cell files of ``DIR/cells``, sorted by id (temporary files are ignored)."""
    folder = Path(out) / CELLS
    if not folder.is_dir():
        return []
    paths = sorted(p for p in folder.glob("*.json") if not p.name.startswith("."))
    return sorted((read_cell(p) for p in paths), key=lambda c: c["id"])


def clean_temporaries(out: Path) -> int:
    """Remove stray ``.*.tmp`` files that an interrupted atomic write left behind; returns the count."""
    n = 0
    for sub in (CELLS, RUNS):
        folder = Path(out) / sub
        if folder.is_dir():
            for p in folder.rglob(".*.tmp"):
                p.unlink(missing_ok=True)
                n += 1
    return n
