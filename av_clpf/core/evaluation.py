"""Deployment evaluation: vectorized randomized episodes of a fixed policy (Table II)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from av_clpf.core.domain import Environment
from av_clpf.core.episodes import run_episodes
from av_clpf.core.metrics import confusion, mean_ci95


@dataclass(frozen=True)
class Rollouts:
    """Per-episode outcomes of ``episodes`` randomized episodes."""

    violations: np.ndarray
    """True constraint violations per episode [episodes]."""
    rewards: np.ndarray
    """Undiscounted nominal reward per episode [episodes]."""
    steps: np.ndarray
    """Episode lengths [steps]."""
    success: np.ndarray
    """Reached a terminal (goal) state before max_steps, bool [episodes]."""
    starts: np.ndarray
    """Start states s_0, int64 [episodes]."""
    states: list[np.ndarray] | None = None
    """With ``record=True``: per episode, the visited states s_0 .. s_T, int64 [T + 1]."""
    actions: list[np.ndarray] | None = None
    """With ``record=True``: per episode, the actions a_0 .. a_{T-1}, int64 [T]."""

    def summary(self) -> dict[str, float]:
        return episode_summary(self.violations, self.rewards, success=self.success, steps=self.steps)


def episode_summary(violations: np.ndarray, rewards: np.ndarray, **columns: np.ndarray) -> dict:
    """Table II's numbers from per-episode values: violations and reward per episode with 95% CIs,
    the mean of every other per-episode column (NaN without episodes), and the episode count.

    One summary for every world (the MDP, highway-env, SUMO), so their results line up key by key.
    """
    v, v_ci = mean_ci95(violations)
    r, r_ci = mean_ci95(rewards)
    out = {"violations": v, "violations_ci95": v_ci, "reward": r, "reward_ci95": r_ci}
    for key, x in columns.items():
        x = np.asarray(x, np.float64)
        out[key] = float(x.mean()) if len(x) else float("nan")
    out["episodes"] = int(len(violations))
    return out


def rollout(
    env: Environment, policy: np.ndarray, episodes: int, rng: np.random.Generator, *, record: bool = False
) -> Rollouts:
    """Run ``episodes`` episodes at once under a deterministic policy, no human present
    (:func:`~av_clpf.core.episodes.run_episodes`).

    With ``record`` the visited states and actions are kept too (videos); the random draws,
    and so the episodes, are the same either way.
    """
    mdp = env.mdp
    visits = run_episodes(env, policy, episodes, rng)
    s, a = visits.states, visits.actions
    out = Rollouts(
        visits.per_episode(env.constraints[s, a].astype(np.float64)),
        visits.per_episode(mdp.rewards[s, a]),
        np.bincount(visits.episode, minlength=episodes).astype(np.int64),
        mdp.terminal[visits.final],
        visits.starts,
    )
    if not record:
        return out
    order = visits.episode_major()
    cuts = np.cumsum(out.steps)[:-1]
    actions = np.split(a[order], cuts)
    nxt = np.split(visits.next_states[order], cuts)
    states = [np.concatenate([[s0], n]).astype(np.int64) for s0, n in zip(visits.starts, nxt, strict=True)]
    return replace(out, states=states, actions=[x.astype(np.int64) for x in actions])


EXACT_TOLERANCE = 1e-12
""":func:`exact_evaluation` stops summing once what the remaining steps can still add to any of its
expectations is at most this (alive mass x steps left x the largest per-step value) [violations,
reward or steps per episode]."""


def exact_evaluation(env: Environment, policy: np.ndarray, starts: np.ndarray) -> dict[str, float]:
    """Table II's expectations under a deterministic policy, exactly, for the capped episode.

    The absorbing chain of pi with the cap T = ``env.max_steps``, from the empirical
    distribution d_0 of ``starts`` (the Monte-Carlo episodes' own start states, so the only
    sampling left is that of the starts): sum_{t<T} d_0 P_pi^t b for b = (true violation,
    reward, 1 per live step) of (s, pi(s)), and the mass d_0 P_pi^T that is still running at
    the cap (1 - arrival). Terminal states absorb (their mass leaves the sum); the sum stops once
    the rest can change no value by more than :data:`EXACT_TOLERANCE`. Keys as
    :meth:`Rollouts.summary` with ``_exact``: ``violations_exact``, ``reward_exact``,
    ``success_exact``, ``steps_exact``.
    """
    keys = ("violations_exact", "reward_exact", "success_exact", "steps_exact")
    starts = np.asarray(starts, np.int64)
    if len(starts) == 0:
        return dict.fromkeys(keys, float("nan"))
    mdp = env.mdp
    s = np.arange(mdp.num_states)
    live = ~mdp.terminal
    chain_t = (sp.diags(live.astype(np.float64)) @ mdp.transitions.policy_matrix(policy)).T.tocsr()
    per_step = np.column_stack(
        [
            np.where(live, env.constraints[s, policy], 0.0),
            np.where(live, mdp.rewards[s, policy], 0.0),
            live.astype(np.float64),
        ]
    )
    scale = max(1.0, float(np.abs(per_step).max()))
    d = np.bincount(starts, minlength=mdp.num_states) / len(starts)  # d_t: alive at t, where
    totals = np.zeros(3)
    for t in range(env.max_steps):
        totals += d @ per_step  # what step t adds in expectation
        d = chain_t @ d
        if d.sum() * (env.max_steps - t - 1) * scale <= EXACT_TOLERANCE:
            break
    v, r, n = totals
    return {
        "violations_exact": float(v),
        "reward_exact": float(r),
        "success_exact": float(1.0 - d[live].sum()),
        "steps_exact": float(n),
    }


def minimum_violations(env: Environment) -> np.ndarray:
    """The fewest true violations on any path from each state to a terminal one, float [S].

    A shortest path over the true constraints: each valid (s, a) costs C(s, a) and leads to
    every successor of positive probability (Dijkstra backwards from the terminal states). No
    policy's episode that arrives has fewer violations; inf where no terminal state is reachable.
    """
    mdp = env.mdp
    s, a = env.all_pairs()
    k = mdp.transitions.successors.shape[2]
    src = np.repeat(s, k)
    dst = mdp.transitions.successors[s, a].reshape(-1).astype(np.int64)
    cost = np.repeat(env.constraints[s, a].astype(np.float64), k)
    keep = mdp.transitions.probabilities[s, a].reshape(-1) > 0
    src, dst, cost = src[keep], dst[keep], cost[keep]
    # One edge per (successor, state) pair, the cheapest: a sparse matrix would sum duplicates.
    key = dst * mdp.num_states + src
    order = np.lexsort((cost, key))
    first = np.ones(order.size, bool)
    first[1:] = key[order][1:] != key[order][:-1]
    pick = order[first]
    n = mdp.num_states
    reverse = sp.csr_matrix((cost[pick], (dst[pick], src[pick])), shape=(n, n))
    goals = np.flatnonzero(mdp.terminal)
    if goals.size == 0:
        return np.full(n, np.inf)
    return csgraph.dijkstra(reverse, directed=True, indices=goals, min_only=True)


def constraint_scores(env: Environment, c_hat: np.ndarray, threshold: float) -> dict[str, float]:
    """C Acc over every valid (s, a) of the environment, with precision, recall, F1, the accuracy
    of a model that predicts no constraint at all (``c_acc_none``), and ``phi_rows``, the number of
    distinct feature rows phi(s, a) among those pairs (how many different inputs C-hat sees)."""
    s, a = env.all_pairs()
    m = confusion(c_hat[s, a] > threshold, env.constraints[s, a])
    return {**{f"c_{k}": v for k, v in m.items()}, "phi_rows": env.phi_rows}
