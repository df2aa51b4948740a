"""Collecting intervention feedback and aggregating it into the data set D (Algorithm 1, lines 6-7).

Each feedback signal is <s, f> with f = 1 if the human intervened in state s (Section V-A).
D stores, for every epoch i, the states labelled under pi_i and, per horizon h, the
sparse h-step occupancy weights W_h[j, (s, pi_i(s))] = sum_{t<h} P(s_t = s | s_0 = s_j, pi_i)
(eq. 8, built by :meth:`~av_clpf.core.lookahead.Lookahead.weights`), so that
CV^h_{pi_i}(s_j) = W_h[j] . C-hat is one sparse product over only the (state, action) pairs
those weights touch. Episodes run in the one episode loop, :func:`~av_clpf.core.episodes.run_episodes`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from av_clpf.core.domain import Environment
from av_clpf.core.episodes import run_episodes
from av_clpf.core.human import observer_policy
from av_clpf.core.lookahead import Lookahead
from av_clpf.core.mdp import TabularMDP


@dataclass(frozen=True)
class Feedback:
    """One epoch of supervised episodes (CollectInterventionFeedback)."""

    states: np.ndarray
    """Visited non-terminal states, in visit order, int64 [n]."""
    labels: np.ndarray
    """f for each visit: True where the human intervened, bool [n]."""
    violations: np.ndarray
    """True where the agent's own action violated a true constraint (not intervened), bool [n]."""
    episodes: int
    """Number of episodes collected."""
    reached_goal: int
    """Episodes that ended in a terminal state before max_steps."""
    episode: np.ndarray | None = None
    """Episode of each visit (0-based within the epoch), int64 [n]; visits are episode-major."""
    step: np.ndarray | None = None
    """Step of each visit within its episode, int64 [n]."""
    actions: np.ndarray | None = None
    """The agent's action pi(s) at each visit (taken unless intervened), int64 [n]."""
    next_states: np.ndarray | None = None
    """Where each visit led: the intervention's target if f = 1, else T(s, pi(s), .), int64 [n]."""

    @property
    def interventions(self) -> int:
        return int(self.labels.sum())

    @property
    def intervention_rate(self) -> float:
        return float(self.labels.mean()) if len(self.labels) else 0.0


def advance(
    env: Environment, states: np.ndarray, actions: np.ndarray, f: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """One supervised step: where f = 1 the domain's intervention acts (``env.intervene``), else
    the agent's action is taken (T(s, a, .)). Every collector (simulated human, a person in a
    window) steps episodes through this one function."""
    nxt = np.empty_like(states)
    if f.any():
        nxt[f] = env.intervene(states[f], rng)
    go = ~f
    if go.any():
        nxt[go] = env.mdp.transitions.sample(states[go], actions[go], rng)
    return nxt


def collect_feedback(
    env: Environment,
    policy: np.ndarray,
    intervention_probability: np.ndarray,
    episodes: int,
    rng: np.random.Generator,
) -> Feedback:
    """Run ``episodes`` supervised episodes at once (:func:`~av_clpf.core.episodes.run_episodes`);
    the human intervenes w.p. P(f=1|s), drawn before each step.

    Visits are returned episode-major (episode, then step), the order a feedback log stores.
    """

    def supervised(s: np.ndarray, a: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        f = rng.random(len(s)) < intervention_probability[s]
        return advance(env, s, a, f, rng), f

    visits = run_episodes(env, policy, episodes, rng, supervised)
    order = visits.episode_major()
    return feedback_from_visits(
        env,
        visits.episode[order],
        visits.step[order],
        visits.states[order],
        visits.marks[order],
        visits.actions[order],
        visits.next_states[order],
        episodes,
        reached_goal=int(env.mdp.terminal[visits.final].sum()),
    )


def feedback_from_visits(
    env: Environment,
    episode: np.ndarray,
    step: np.ndarray,
    states: np.ndarray,
    labels: np.ndarray,
    actions: np.ndarray,
    next_states: np.ndarray,
    episodes: int,
    reached_goal: int,
) -> Feedback:
    """A :class:`Feedback` from episode-major visits; a violation is a true constraint on a pair
    the agent took (not intervened)."""
    states = np.asarray(states, np.int64)
    labels = np.asarray(labels, bool)
    actions = np.asarray(actions, np.int64)
    return Feedback(
        states=states,
        labels=labels,
        violations=env.constraints[states, actions] & ~labels,
        episodes=int(episodes),
        reached_goal=int(reached_goal),
        episode=np.asarray(episode, np.int64),
        step=np.asarray(step, np.int64),
        actions=actions,
        next_states=np.asarray(next_states, np.int64),
    )


def occupancy_weights(
    mdp: TabularMDP,
    policy: np.ndarray,
    starts: np.ndarray,
    h_max: int,
    lookahead: np.ndarray | None = None,
    floor: float = 0.0,
) -> list[sp.csr_matrix]:
    """W_h for h = 1..h_max (eqs. 6, 8): :meth:`~av_clpf.core.lookahead.Lookahead.weights`."""
    return Lookahead(mdp, policy, lookahead).weights(starts, h_max, floor)


class FeedbackData:
    """The aggregated data set D of (state, feedback, policy-at-collection-time) (Algorithm 1, line 7).

    Repeated visits of a state within one epoch share one row (they share CV^h); a row keeps
    how many visits were and were not intervened. Raw visits are kept for bootstrapping.
    """

    def __init__(self, mdp: TabularMDP, h_max: int, observer_eps: float = 0.0, floor: float = 0.0) -> None:
        self.mdp = mdp
        self.h_max = h_max
        self.observer_eps = observer_eps
        self.floor = floor
        self._blocks: list[dict] = []

    def add(self, feedback: Feedback, policy: np.ndarray, true_probability: np.ndarray | None = None) -> None:
        """Aggregate one epoch's feedback collected under ``policy`` (the true intervention
        probabilities, if given, are kept for scoring only)."""
        if len(feedback.states) == 0:
            return
        rows, inverse = np.unique(feedback.states, return_inverse=True)
        n1 = np.bincount(inverse, weights=feedback.labels, minlength=len(rows))
        n0 = np.bincount(inverse, minlength=len(rows)) - n1
        look = observer_policy(self.mdp, policy, self.observer_eps) if self.observer_eps > 0 else None
        weights = Lookahead(self.mdp, policy, look).weights(rows, self.h_max, self.floor)
        self._blocks.append(
            {
                "rows": rows,
                "n1": n1,
                "n0": n0,
                "weights": weights,
                "visit_row": inverse,
                "visit_label": feedback.labels.copy(),
                "p_true": None if true_probability is None else true_probability[rows],
            }
        )

    @property
    def num_rows(self) -> int:
        return sum(len(b["rows"]) for b in self._blocks)

    @property
    def num_visits(self) -> int:
        return sum(len(b["visit_row"]) for b in self._blocks)

    @property
    def num_interventions(self) -> int:
        return int(sum(b["visit_label"].sum() for b in self._blocks))

    def assemble(self) -> AssembledData:
        """Stack every epoch's block over one global set of (s, a) pairs."""
        blocks = self._blocks
        pairs = np.unique(np.concatenate([b["weights"][-1].indices for b in blocks]))
        mats = [
            sp.vstack([b["weights"][h] for b in blocks], format="csr")[:, pairs] for h in range(self.h_max)
        ]
        offs = np.cumsum([0] + [len(b["rows"]) for b in blocks])
        visit_row = np.concatenate([b["visit_row"] + o for b, o in zip(blocks, offs[:-1], strict=True)])
        return AssembledData(
            pairs=pairs,
            weights=mats,
            n1=np.concatenate([b["n1"] for b in blocks]),
            n0=np.concatenate([b["n0"] for b in blocks]),
            states=np.concatenate([b["rows"] for b in blocks]),
            visit_row=visit_row,
            visit_label=np.concatenate([b["visit_label"] for b in blocks]),
            true_probability=(
                None
                if any(b["p_true"] is None for b in blocks)
                else np.concatenate([b["p_true"] for b in blocks])
            ),
        )


@dataclass(frozen=True)
class AssembledData:
    """D in matrix form: rows = (epoch, state), columns = the (s, a) pairs CV^h depends on."""

    pairs: np.ndarray
    """Flat pair ids s * A + a, sorted, int64 [M]."""
    weights: list[sp.csr_matrix]
    """W_h for h = 1..h_max, each [N, M]."""
    n1: np.ndarray
    """Intervened visits per row [N]."""
    n0: np.ndarray
    """Non-intervened visits per row [N]."""
    states: np.ndarray
    """The state of each row [N]."""
    visit_row: np.ndarray
    """Row of each raw visit (for bootstrap resampling) [n]."""
    visit_label: np.ndarray
    """Label of each raw visit [n]."""
    true_probability: np.ndarray | None = None
    """The simulated human's P(f=1|s) per row, for scoring only [N]."""

    def pair_visits(self) -> np.ndarray:
        """Expected visits of each pair of :attr:`pairs` in D's h-step windows, [M]: sum_j
        (n1_j + n0_j) W_hmax[j, p] (eq. 8's weights of the largest horizon), the evidence D holds
        about C(p) [expected visits]."""
        return np.asarray(self.weights[-1].T @ (self.n1 + self.n0), np.float64).reshape(-1)

    def bootstrap_counts(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(n1, n0) of one bootstrap resample of the raw visits."""
        n = len(self.visit_row)
        pick = rng.integers(0, n, size=n)
        rows, lab = self.visit_row[pick], self.visit_label[pick]
        m = len(self.n1)
        n1 = np.bincount(rows[lab], minlength=m).astype(np.float64)
        n0 = np.bincount(rows[~lab], minlength=m).astype(np.float64)
        return n1, n0
