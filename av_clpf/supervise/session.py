"""A supervision session: Algorithm 1 with a person in place of the simulated human.

``RUN_DIR`` holds the session's settings (``supervise.json``), the feedback log
(``feedback.jsonl``, :mod:`av_clpf.core.feedback_log`) with the policies it names
(``policies/``), and, once every epoch is done, the run files ``evaluate``, ``render`` and the
reports read (``config.json``, ``models.pt``, ``metrics.json``).

Episode k of epoch i draws its start, transitions and intervention targets from its own stream
(:func:`~av_clpf.core.training.collection_rng` of ``seed, i, k``), so a resumed session
shows the same episodes it would have shown. Each episode is written, flushed and fsync'ed when
it ends: a crash or a closed window loses at most the episode in progress. Rerunning the same
command resumes: the logged epochs are learned again from the log (bit for bit what the session
learned; the policies' ids are checked) and the session goes on with the first missing episode.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from av_clpf.core.config import DeployConfig, HumanConfig, TrainConfig
from av_clpf.core.domain import Environment
from av_clpf.core.ensemble import ConstraintEnsemble
from av_clpf.core.feedback import Feedback, advance, feedback_from_visits
from av_clpf.core.feedback_log import (
    LOG_NAME,
    FeedbackLog,
    FeedbackLogWriter,
    check_participant,
    read_log,
    save_policy,
)
from av_clpf.core.training import (
    EpochFeedback,
    FeedbackSource,
    collection_rng,
    predict_constraints,
    train_agent,
)
from av_clpf.errors import InputError
from av_clpf.experiments.domains import state_decoder
from av_clpf.experiments.runs import RunSpec, is_complete, save_run
from av_clpf.files import check_writable, write_json
from av_clpf.supervise.window import Quit, SupervisionWindow, WindowConfig

SETTINGS_NAME = "supervise.json"
"""The session's settings in RUN_DIR; a rerun must match them (it may add epochs)."""


@dataclass(frozen=True)
class Study:
    """The settings of one session (``supervise.json``)."""

    domain: str
    scenario: str
    agent: str
    seed: int
    epochs: int
    episodes: int
    participant: str

    def check_resume(self, run_dir: Path) -> None:
        """A rerun must be the same study (more epochs are allowed); InputError naming the change."""
        path = run_dir / SETTINGS_NAME
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise InputError(f"{path}: unreadable session settings ({err})") from None
        mine = self.__dict__
        for key, value in mine.items():
            if key == "epochs":
                continue
            if old.get(key) != value:
                raise InputError(
                    f"{run_dir} holds a session with {key} = {old.get(key)!r}, not {value!r}: "
                    "rerun with the same settings to resume, or use another --out"
                )


class PersonSource(FeedbackSource):
    """Feedback from a person in the window; logged episodes of a resumed session are kept.

    Args:
        env: The environment.
        view: A :class:`~av_clpf.supervise.grid_view.GridView` or
            :class:`~av_clpf.supervise.road_view.RoadView` of it.
        window: The window.
        writer: The log writer (append).
        logged: What the log already holds.
        study: The session's settings.
        run_dir: Where the policies are kept.
        show_model: Show C-hat in the view.
    """

    def __init__(
        self,
        env: Environment,
        view,
        window: SupervisionWindow,
        writer: FeedbackLogWriter,
        logged: FeedbackLog,
        study: Study,
        run_dir: Path,
        show_model: bool = False,
    ) -> None:
        self.env, self.view, self.window, self.writer = env, view, window, writer
        self.logged, self.study, self.run_dir = logged, study, run_dir
        self.view.show_model = show_model

    def collect(self, epoch: int, policy: np.ndarray) -> list[EpochFeedback]:
        pid = save_policy(self.run_dir, policy)
        have = self.logged.epochs.get(epoch)
        if have is not None and have.policy != pid:
            raise InputError(
                f"{self.logged.path}:{have.line}: epoch {epoch} was collected under policy {have.policy}, "
                f"but this session computes {pid} (the log is from other settings or another av-clpf)"
            )
        parts: list[Feedback] = [] if have is None else [have.feedback]
        done = set() if have is None else set(have.episodes)
        for k in range(self.study.episodes):
            if k not in done:
                parts.append(self._episode(epoch, k, policy, pid))
        return [EpochFeedback(_concat(self.env, parts), policy, None)]

    def _episode(self, epoch: int, k: int, policy: np.ndarray, pid: str) -> Feedback:
        env, win, view, st = self.env, self.window, self.view, self.study
        rng = collection_rng(st.seed, epoch, k)
        s = int(env.sample_starts(rng, 1)[0])
        if env.mdp.terminal[s]:
            raise InputError(f"{env.name}: an episode starts in a terminal state")
        view.start_episode(s)
        rows = []
        for t in range(env.max_steps):
            a = int(policy[s])
            win.status = (
                f"epoch {epoch}/{st.epochs}   episode {k + 1}/{st.episodes}   step {t}   "
                f"participant {st.participant}"
            )
            d = win.decide(view.frame(s, a), echo=f"epoch={epoch} episode={k} step={t} state={s}")
            f = np.array([d.intervened])
            nxt = int(advance(env, np.array([s]), np.array([a]), f, rng)[0])
            win.play(view.transition(s, a, d.intervened, nxt), alert=d.intervened)
            rows.append((t, s, d.intervened, a, nxt, d.shown, d.response))
            s = nxt
            if env.mdp.terminal[s]:
                break
        step, states, labels, actions, nexts, shown, responses = (list(c) for c in zip(*rows, strict=True))
        fb = feedback_from_visits(
            env,
            np.full(len(rows), k),
            np.array(step),
            np.array(states),
            np.array(labels),
            np.array(actions),
            np.array(nexts),
            episodes=1,
            reached_goal=int(env.mdp.terminal[s]),
        )
        self.writer.write_lines(self.writer.records(epoch, fb, pid, np.array(shown), responses))
        n_f = int(fb.labels.sum())
        outcome = "reached the goal" if env.mdp.terminal[s] else f"stopped at the step cap ({env.max_steps})"
        win.screen_text(
            [
                f"Episode {k + 1} of {st.episodes} done (epoch {epoch})",
                f"the agent {outcome} after {len(rows)} steps",
                f"you intervened {n_f} time(s)",
                "saved to the feedback log",
            ]
        )
        win.wait(win.config.episode_seconds)
        return fb

    def run_learning(self, epoch, learn):
        st = self.study
        logged = self.logged.epochs.get(epoch)
        replay = logged is not None and len(logged.episodes) >= st.episodes

        def lines(elapsed: float) -> list[str]:
            bar = "#" * (epoch - 1) + ">" + "." * (st.epochs - epoch)
            return [
                f"Training: epoch {epoch} of {st.epochs}   [{bar}]",
                ("replaying this epoch from the feedback log" if replay else "your feedback is saved")
                + f"; fitting the models and re-planning ({elapsed:.0f} s)",
                "the next epoch starts with the new policy",
            ]

        return self.window.run(learn, lines)

    def epoch_done(self, epoch: int, metrics: dict, ensemble: ConstraintEnsemble) -> None:
        st, win = self.study, self.window
        if self.view.show_model:
            self.view.c_hat = predict_constraints(ensemble, self.env)
        win.say(f"epoch_done epoch={epoch} interventions={metrics['interventions']}")
        lines = [
            f"Epoch {epoch} of {st.epochs} trained",
            f"{metrics['interventions']} interventions in {metrics['visits']} decisions this epoch "
            f"({metrics['interventions_per_episode']:.1f} per episode)",
        ]
        if self.view.show_model:
            lines.append(f"model: C Acc {metrics['c_acc']:.3f}, C F1 {metrics['c_f1']:.3f} (--show-model)")
        lines.append("the next epoch starts now" if epoch < st.epochs else "the study is complete: thank you")
        win.screen_text(lines)
        win.wait(win.config.epoch_seconds)


def _concat(env: Environment, parts: list[Feedback]) -> Feedback:
    """One epoch's feedback from its episodes, episode-major."""
    cat = {k: np.concatenate([getattr(p, k) for p in parts]) for k in ("episode", "step", "states", "labels")}
    order = np.lexsort((cat["step"], cat["episode"]))
    col = {k: v[order] for k, v in cat.items()}
    more = {k: np.concatenate([getattr(p, k) for p in parts])[order] for k in ("actions", "next_states")}
    return feedback_from_visits(
        env,
        col["episode"],
        col["step"],
        col["states"],
        col["labels"],
        more["actions"],
        more["next_states"],
        episodes=sum(p.episodes for p in parts),
        reached_goal=sum(p.reached_goal for p in parts),
    )


def make_view(domain: str, env: Environment):
    """The domain's view: the grid for box-pushing, the highway-env scene for AV."""
    if domain == "av":
        from av_clpf.supervise.road_view import RoadView

        return RoadView(env)
    from av_clpf.supervise.grid_view import GridView

    return GridView(env)


def supervise(
    study: Study,
    env: Environment,
    human: HumanConfig,
    run_dir: Path,
    *,
    show_model: bool = False,
    window: WindowConfig | None = None,
    echo: bool = False,
) -> dict:
    """Run (or resume) a session. Returns ``{"status": "complete"|"quit", "epochs", "decisions"}``."""
    check_participant(study.participant)
    run_dir = check_writable(run_dir)
    log_path = run_dir / LOG_NAME
    settings = run_dir / SETTINGS_NAME
    decode = state_decoder(env)
    if settings.exists():
        study.check_resume(run_dir)
    elif log_path.exists() and log_path.stat().st_size:
        raise InputError(f"{log_path} exists without {SETTINGS_NAME}: not a supervise run directory")
    logged = FeedbackLog(log_path, study.participant)
    if log_path.exists():
        logged = read_log(log_path, env, study.domain, decode)
        if logged.participant not in (None, study.participant):
            raise InputError(f"{log_path}: a log of participant {logged.participant!r}")
        if logged.num_epochs > study.epochs:
            raise InputError(f"{log_path} holds {logged.num_epochs} epochs; --epochs {study.epochs} is fewer")
        size = log_path.stat().st_size
        if size > logged.valid_bytes:  # drop the episode a crash cut short before appending
            with open(log_path, "r+b") as fh:
                fh.truncate(logged.valid_bytes)
            print(
                f"av-clpf: resuming {run_dir}: dropped {size - logged.valid_bytes} bytes of a cut episode",
                file=sys.stderr,
            )
    write_json(settings, study.__dict__)
    config = TrainConfig(epochs=study.epochs, episodes_per_epoch=study.episodes)
    spec = RunSpec(study.domain, study.scenario, study.agent, study.seed, human, config, DeployConfig())
    if is_complete(run_dir, spec):
        print(f"{run_dir}: the session is complete ({study.epochs} epochs); nothing to do")
        return {"status": "complete", "epochs": study.epochs, "decisions": logged.records}
    view = make_view(study.domain, env)
    frame = view.frame(int(env.sample_starts(np.random.default_rng(0), 1)[0]), None)
    win = SupervisionWindow(
        f"{study.participant} - {env.name}",
        (frame.shape[1], frame.shape[0]),
        window,
        screenshots=run_dir / "screenshots",
        echo=echo,
    )
    writer = FeedbackLogWriter(log_path, env, study.domain, decode, study.participant)
    source = PersonSource(env, view, win, writer, logged, study, run_dir, show_model)
    try:
        result = train_agent(env, study.agent, human, config, study.seed, progress=False, source=source)
    except Quit:
        done = read_log(log_path, env, study.domain, decode, quiet=True)
        print(
            f"av-clpf supervise: stopped by the participant; {done.records} decisions of "
            f"{sum(len(e.episodes) for e in done.epochs.values())} complete episodes are in {log_path}. "
            "Rerun the same command to resume."
        )
        return {"status": "quit", "epochs": done.num_epochs, "decisions": done.records}
    finally:
        writer.close()
        win.close()
    save_run(run_dir, spec, result)
    done = read_log(log_path, env, study.domain, decode, quiet=True)
    print(f"av-clpf supervise: {done.records} decisions in {log_path}; wrote {run_dir}/metrics.json")
    return {"status": "complete", "epochs": study.epochs, "decisions": done.records}


__all__ = ["PersonSource", "Study", "supervise"]
