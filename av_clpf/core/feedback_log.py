"""Feedback logs: every supervised decision as one JSON line, and learning from them offline.

One format serves the simulated human (``av-clpf train --log-feedback``), a person in the
supervision window (``av-clpf supervise``) and feedback a lab collected elsewhere
(``av-clpf train --feedback FILE ...``). A log is append-only JSON Lines, one record per
decision (a visit <s, f> of Section V-A, with what happened next)::

    {"schema": 1, "participant": "P07", "env": "train", "domain": "box-pushing",
     "epoch": 1, "episode": 0, "step": 3, "state": 1234,
     "tuple": {"x": 4, "y": 2, "x_g": 9, "y_g": 5, "rug": 1},
     "action": 2, "f": 1, "next": 1201, "time": 1767225600.25, "response_s": 0.61,
     "policy": "3f2a9c0d1b7e4a55", "end": null}

* ``epoch`` (1-based) and ``episode`` (0-based within the epoch) name the episode; ``step`` its
  decisions 0, 1, ...; the last decision of a finished episode has ``end`` = ``"goal"`` or
  ``"cap"`` (the step cap), so an episode cut short by a crash is recognisable and dropped.
* ``state`` is the discrete state index and ``tuple`` its decoded state (checked against the
  environment on reading); ``action`` is the agent's action pi_i(s), taken unless f = 1;
  ``next`` is where the step led (the domain's intervention when f = 1).
* ``time`` is the wall-clock time [s since the epoch] the state was shown (or simulated);
  ``response_s`` the person's reaction time to the intervention [s] (null otherwise).
* ``policy`` is :func:`policy_id` of pi_i. The policies themselves are kept beside the log,
  in ``policies/<id>.npz``, so eq. 8's W_h can be rebuilt under the policy in force at
  collection time (:class:`LogSource`). Without that file the policy must be the one the
  training run recomputes (same settings and seed), which the id checks.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from av_clpf.core.config import HumanConfig
from av_clpf.core.domain import Environment
from av_clpf.core.feedback import Feedback, feedback_from_visits
from av_clpf.core.human import SimulatedHuman
from av_clpf.core.training import EpochFeedback, FeedbackSource
from av_clpf.errors import InputError
from av_clpf.files import atomic_write

SCHEMA = 1
"""Version of the record format; a log of another version is refused."""
LOG_NAME = "feedback.jsonl"
"""The log's name inside a run directory."""
POLICY_DIR = "policies"
"""Folder beside a log holding the policies it names, ``<id>.npz``."""
ENDS = ("goal", "cap")
"""How a finished episode ended: the goal (a terminal state) or the step cap."""
_ID = re.compile(r"^[0-9a-f]{16}$")
_FIELDS = {
    "schema": int,
    "participant": str,
    "env": str,
    "domain": str,
    "epoch": int,
    "episode": int,
    "step": int,
    "state": int,
    "tuple": dict,
    "action": int,
    "f": int,
    "next": int,
    "time": float,
    "policy": str,
}

Decoder = Callable[[np.ndarray], dict[str, np.ndarray]]
"""states [n] -> the decoded state tuple as named int arrays
(:func:`av_clpf.experiments.domains.state_decoder`)."""


def policy_id(policy: np.ndarray) -> str:
    """A content hash of a deterministic policy [S]: 16 hex digits of SHA-256 over int64."""
    data = np.ascontiguousarray(policy, dtype=np.int64).tobytes()
    return hashlib.sha256(data).hexdigest()[:16]


def simulated_participant(human: HumanConfig) -> str:
    """The participant name of the simulated human H = <eps, h, beta> in a log."""
    beta = ",".join(f"{b:g}" for b in human.beta)
    return f"simulated(eps={human.eps:g},h={human.horizon},beta={beta})"


def check_participant(participant: str) -> str:
    """A participant id: printable, one line, not the simulated human's; else InputError."""
    if not participant or not participant.isprintable() or len(participant) > 100:
        raise InputError(f"participant id must be 1-100 printable characters, got {participant!r}")
    if participant.startswith("simulated("):
        raise InputError("participant ids starting with 'simulated(' are reserved for the simulated human")
    return participant


def save_policy(directory: Path, policy: np.ndarray) -> str:
    """Keep ``policy`` as ``directory/policies/<id>.npz`` (once; atomic) and return its id."""
    pid = policy_id(policy)
    path = Path(directory) / POLICY_DIR / f"{pid}.npz"
    if not path.is_file():
        buf = io.BytesIO()
        dtype = np.int8 if int(np.max(policy, initial=0)) < 128 else np.int32
        np.savez_compressed(buf, policy=np.asarray(policy).astype(dtype))
        atomic_write(path, buf.getvalue())
    return pid


def load_policy(directory: Path, pid: str, num_states: int) -> np.ndarray | None:
    """The policy ``pid`` kept beside a log, or None if it is not there; InputError if the file
    does not hold that policy."""
    path = Path(directory) / POLICY_DIR / f"{pid}.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            policy = z["policy"].astype(np.int64)
    except (OSError, ValueError, KeyError) as err:
        raise InputError(f"{path}: unreadable policy file ({err})") from None
    if policy.shape != (num_states,) or policy_id(policy) != pid:
        raise InputError(f"{path}: does not hold policy {pid} over {num_states} states")
    return policy


# -- writing -------------------------------------------------------------------------------------
class FeedbackLogWriter:
    """Appends episodes to a log; each :meth:`write_lines` is one write, flushed and fsync'ed.

    Args:
        path: The log file (created if missing; never truncated).
        env: The environment the feedback is collected on.
        domain: Its domain (``box-pushing`` or ``av``).
        decode: The domain's state decoder.
        participant: Who gave the feedback.
    """

    def __init__(self, path: Path, env: Environment, domain: str, decode: Decoder, participant: str) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.env = env
        self.decode = decode
        self._head = {"schema": SCHEMA, "participant": participant, "env": env.name, "domain": domain}
        self._file = open(self.path, "ab")  # noqa: SIM115  (kept open for the run)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> FeedbackLogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def records(
        self,
        epoch: int,
        feedback: Feedback,
        pid: str,
        times: np.ndarray | None = None,
        responses: list[float | None] | None = None,
    ) -> list[str]:
        """The JSON lines of every visit of ``feedback`` (episode-major) collected under ``pid``."""
        fb = feedback
        n = len(fb.states)
        decoded = self.decode(fb.states)
        names = list(decoded)
        cols = [np.asarray(decoded[k]).tolist() for k in names]
        last = np.ones(n, bool)
        last[:-1] = fb.episode[1:] != fb.episode[:-1]
        terminal = self.env.mdp.terminal
        now = time.time()
        lines = []
        for i in range(n):
            end = None
            if last[i]:
                end = "goal" if terminal[fb.next_states[i]] else "cap"
            rec = {
                **self._head,
                "epoch": int(epoch),
                "episode": int(fb.episode[i]),
                "step": int(fb.step[i]),
                "state": int(fb.states[i]),
                "tuple": {k: c[i] for k, c in zip(names, cols, strict=True)},
                "action": int(fb.actions[i]),
                "f": int(fb.labels[i]),
                "next": int(fb.next_states[i]),
                "time": round(float(now if times is None else times[i]), 3),
                "response_s": None if responses is None or responses[i] is None else round(responses[i], 3),
                "policy": pid,
                "end": end,
            }
            lines.append(json.dumps(rec, separators=(", ", ": ")))
        return lines

    def write_lines(self, lines: list[str]) -> None:
        """Append lines in one write; flushed and fsync'ed, so they survive a crash."""
        if not lines:
            return
        self._file.write(("\n".join(lines) + "\n").encode())
        self._file.flush()
        os.fsync(self._file.fileno())


def log_simulated(writer: FeedbackLogWriter, directory: Path) -> Callable[[int, EpochFeedback], None]:
    """A :class:`~av_clpf.core.training.SimulatedSource` log hook: each epoch in one write
    (the simulation is deterministic; a person's window writes every episode)."""

    def log(epoch: int, block: EpochFeedback) -> None:
        pid = save_policy(directory, block.policy)
        writer.write_lines(writer.records(epoch, block.feedback, pid))

    return log


# -- reading -------------------------------------------------------------------------------------
@dataclass
class LoggedEpoch:
    """One epoch of a log: its visits, episode-major, and the policy they were collected under."""

    policy: str
    line: int
    """Line of the epoch's first record (1-based), for messages."""
    feedback: Feedback
    episodes: list[int]


@dataclass
class FeedbackLog:
    """A validated log: complete episodes only, grouped by epoch."""

    path: Path
    participant: str | None
    epochs: dict[int, LoggedEpoch] = field(default_factory=dict)
    valid_bytes: int = 0
    """Bytes up to the end of the last complete episode (a resume truncates the file here)."""
    records: int = 0
    """Decisions kept."""

    @property
    def num_epochs(self) -> int:
        return max(self.epochs, default=0)

    def episodes(self, epoch: int) -> list[int]:
        e = self.epochs.get(epoch)
        return [] if e is None else e.episodes


def warn(message: str) -> None:
    print(f"av-clpf: warning: {message}", file=sys.stderr)


def _check_record(rec: object, where: str, env: Environment, domain: str) -> dict:
    if not isinstance(rec, dict):
        raise InputError(f"{where}: not a JSON object")
    if "schema" not in rec:
        raise InputError(f"{where}: no schema version")
    if rec["schema"] != SCHEMA:
        raise InputError(f"{where}: schema version {rec['schema']!r}; this av-clpf reads version {SCHEMA}")
    for key, kind in _FIELDS.items():
        if key not in rec:
            raise InputError(f"{where}: field {key!r} is missing")
        value = rec[key]
        ok = isinstance(value, kind) and not isinstance(value, bool)
        if kind is float:
            ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        if key == "f":
            ok = value in (0, 1)
        if not ok:
            raise InputError(f"{where}: field {key!r} must be {kind.__name__}, got {value!r}")
    if rec["domain"] != domain:
        raise InputError(f"{where}: feedback of the {rec['domain']!r} domain, but training is on {domain!r}")
    if rec["env"] != env.name:
        raise InputError(f"{where}: unknown environment {rec['env']!r} (training on {env.name!r})")
    s_count, a_count = env.mdp.action_mask.shape
    for key in ("state", "next"):
        if not 0 <= rec[key] < s_count:
            raise InputError(f"{where}: {key} {rec[key]} out of range [0, {s_count}) of {env.name!r}")
    if not 0 <= rec["action"] < a_count or not env.mdp.action_mask[rec["state"], rec["action"]]:
        raise InputError(f"{where}: action {rec['action']} is not valid in state {rec['state']}")
    if env.mdp.terminal[rec["state"]]:
        raise InputError(f"{where}: state {rec['state']} is terminal; no decision is made there")
    if rec["epoch"] < 1 or rec["episode"] < 0 or rec["step"] < 0:
        raise InputError(f"{where}: epoch must be >= 1, episode and step >= 0")
    if not _ID.match(rec["policy"]):
        raise InputError(f"{where}: policy id must be 16 hex digits, got {rec['policy']!r}")
    if rec.get("end") not in (None, *ENDS):
        raise InputError(f"{where}: end must be null, 'goal' or 'cap', got {rec.get('end')!r}")
    return rec


def read_log(
    path: Path, env: Environment, domain: str, decode: Decoder, *, quiet: bool = False
) -> FeedbackLog:
    """Read and validate a log against ``env``; every problem is an InputError naming file:line.

    A last line that is not valid JSON (a write cut short) is skipped with a warning, and so is
    a last episode without its ``end`` record. Nothing is returned from a log with any other fault.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise InputError(f"{path}: cannot read the feedback log ({err.strerror or err})") from None
    lines = raw.split(b"\n")
    offsets = np.cumsum([0] + [len(x) + 1 for x in lines])
    if lines and lines[-1] == b"":
        lines = lines[:-1]
    log = FeedbackLog(path, None)
    rows: list[tuple] = []  # (epoch, episode, step, state, f, action, next, end, line)
    tuples: list[dict] = []
    seen: dict[tuple[int, int], int] = {}
    current: tuple[int, int] | None = None
    current_end: object = "start"
    policy_of: dict[int, tuple[str, int]] = {}
    complete_rows = 0
    for i, line in enumerate(lines):
        where = f"{path}:{i + 1}"
        if not line.strip():
            raise InputError(f"{where}: empty line")
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            if i == len(lines) - 1:
                if not quiet:
                    warn(f"{where}: truncated last line skipped ({err.msg})")
                break
            raise InputError(f"{where}: not valid JSON ({err.msg})") from None
        rec = _check_record(rec, where, env, domain)
        if log.participant is None:
            log.participant = rec["participant"]
        elif rec["participant"] != log.participant:
            raise InputError(
                f"{where}: participant {rec['participant']!r} in a log of {log.participant!r} "
                "(one log per participant)"
            )
        key = (rec["epoch"], rec["episode"])
        if key != current:
            if current is not None and current_end is None:
                raise InputError(
                    f"{where}: episode {current[1]} of epoch {current[0]} stops without its end record"
                )
            if key in seen:
                raise InputError(
                    f"{where}: episode {key[1]} of epoch {key[0]} already ended at line {seen[key]}"
                )
            if rows and key < (rows[-1][0], rows[-1][1]):
                raise InputError(f"{where}: episode {key[1]} of epoch {key[0]} is out of order")
            if rec["step"] != 0:
                raise InputError(
                    f"{where}: episode {key[1]} of epoch {key[0]} starts at step {rec['step']}, not 0"
                )
            current = key
        elif rec["step"] != rows[-1][2] + 1:
            raise InputError(f"{where}: step {rec['step']} follows step {rows[-1][2]}")
        elif env.mdp.terminal[rows[-1][6]] or rows[-1][6] != rec["state"]:
            raise InputError(
                f"{where}: state {rec['state']} does not follow the previous step's next {rows[-1][6]}"
            )
        pol = policy_of.setdefault(rec["epoch"], (rec["policy"], i + 1))
        if pol[0] != rec["policy"]:
            raise InputError(
                f"{where}: policy {rec['policy']} within epoch {rec['epoch']} of policy {pol[0]} "
                f"(line {pol[1]})"
            )
        current_end = rec.get("end")
        rows.append(
            (
                rec["epoch"],
                rec["episode"],
                rec["step"],
                rec["state"],
                rec["f"],
                rec["action"],
                rec["next"],
                i + 1,
            )
        )
        tuples.append(rec["tuple"])
        if current_end is not None:
            if current_end == "goal" and not env.mdp.terminal[rec["next"]]:
                raise InputError(f"{where}: end 'goal' but state {rec['next']} is not a goal state")
            seen[key] = i + 1
            complete_rows = len(rows)
            log.valid_bytes = int(offsets[i + 1])
    if len(rows) > complete_rows:
        first = rows[complete_rows]
        if not quiet:
            warn(
                f"{path}:{first[7]}: episode {first[1]} of epoch {first[0]} has no end record "
                f"(cut short); its {len(rows) - complete_rows} decisions are skipped"
            )
        rows, tuples = rows[:complete_rows], tuples[:complete_rows]
    _check_tuples(path, rows, tuples, decode)
    _group(log, env, rows, policy_of)
    return log


def _check_tuples(path: Path, rows: list[tuple], tuples: list[dict], decode: Decoder) -> None:
    """Each record's decoded tuple must be the environment's decoding of its state."""
    if not rows:
        return
    states = np.array([r[3] for r in rows], np.int64)
    for name, values in decode(states).items():
        for j, (v, t) in enumerate(zip(np.asarray(values).tolist(), tuples, strict=True)):
            if t.get(name) != v:
                r = rows[j]
                raise InputError(
                    f"{path}:{r[7]}: state {r[3]} decodes to {name}={v} in this environment, but the "
                    f"log says {t.get(name)!r} (another map or network?)"
                )


def _group(log: FeedbackLog, env: Environment, rows: list[tuple], policy_of: dict) -> None:
    if not rows:
        return
    a = np.array([r[:7] for r in rows], np.int64)
    epochs = np.unique(a[:, 0])
    missing = sorted(set(range(1, int(epochs.max()) + 1)) - set(epochs.tolist()))
    if missing:
        raise InputError(f"{log.path}: epoch {missing[0]} is missing (epochs build on each other)")
    terminal = env.mdp.terminal
    for e in epochs.tolist():
        m = a[a[:, 0] == e]
        episodes = sorted(set(m[:, 1].tolist()))
        ends = np.ones(len(m), bool)
        ends[:-1] = m[1:, 1] != m[:-1, 1]
        log.epochs[int(e)] = LoggedEpoch(
            policy=policy_of[e][0],
            line=policy_of[e][1],
            feedback=feedback_from_visits(
                env,
                episode=m[:, 1],
                step=m[:, 2],
                states=m[:, 3],
                labels=m[:, 4].astype(bool),
                actions=m[:, 5],
                next_states=m[:, 6],
                episodes=len(episodes),
                reached_goal=int(terminal[m[ends, 6]].sum()),
            ),
            episodes=episodes,
        )
    log.records = len(rows)


class LogSource(FeedbackSource):
    """Feedback from logs (``train --feedback``): epoch i of the run is epoch i of every log.

    Each log's block of an epoch keeps its own logged policy, so W_h (eq. 8) is built under the
    policy in force when that feedback was collected: the one kept in ``policies/`` beside the
    log, else this run's pi_i if the ids agree. Logs of the simulated human that this run
    simulates also get its true P(f = 1 | s) for scoring (``i_acc_true``).
    """

    def __init__(self, logs: list[FeedbackLog], env: Environment, human: HumanConfig | None = None) -> None:
        self.logs = logs
        self.env = env
        self.human = None if human is None else SimulatedHuman(human, env)
        self.simulated = None if human is None else simulated_participant(human)
        self._warned: set[Path] = set()
        n = env.mdp.num_states
        self._kept = {
            (log.path, e): load_policy(log.path.parent, ep.policy, n)
            for log in logs
            for e, ep in log.epochs.items()
        }

    def collect(self, epoch: int, policy: np.ndarray) -> list[EpochFeedback]:
        blocks = []
        own = policy_id(policy)
        for log in self.logs:
            ep = log.epochs.get(epoch)
            if ep is None:
                continue
            logged = self._kept[(log.path, epoch)]
            if logged is None:
                if ep.policy != own:
                    raise InputError(
                        f"{log.path}:{ep.line}: policy {ep.policy} of epoch {epoch} is not in "
                        f"{log.path.parent / POLICY_DIR} and is not this run's pi_{epoch - 1} ({own}); "
                        "train with the settings and seed of the log, or supply the policy file"
                    )
                logged = policy
            elif ep.policy != own and log.path not in self._warned:
                self._warned.add(log.path)
                warn(
                    f"{log.path}: epoch {epoch} was collected under policy {ep.policy}, not this run's "
                    f"{own}; W_h uses the logged policy"
                )
            p_true = None
            if self.human is not None and log.participant == self.simulated:
                p_true = self.human.intervention_probability(logged)
            blocks.append(EpochFeedback(ep.feedback, logged, p_true))
        if not blocks:
            raise InputError(f"no feedback for epoch {epoch} in {', '.join(str(x.path) for x in self.logs)}")
        return blocks


def read_logs(paths: list[Path], env: Environment, domain: str, decode: Decoder) -> list[FeedbackLog]:
    """Read several logs; each must hold at least one complete episode."""
    logs = []
    for p in paths:
        log = read_log(Path(p), env, domain, decode)
        if not log.epochs:
            raise InputError(f"{p}: no complete episode in the feedback log")
        logs.append(log)
    return logs
