"""Benchmarks: our solvers against ``mdpsolver``, and the end-to-end cost of the pipeline.

Section ``solvers``: our solvers against ``mdpsolver`` on the box-pushing MDP and a random
sparse MDP. Section ``e2e`` (:func:`run_e2e_bench`): seconds per training epoch and per
10,000 evaluation episodes for each domain, and the solve on the largest bundled network.

Timing protocol (medians over ``repeats``):

* ours: each solver is called once untimed first (numba compile or cache load),
  then timed end to end; ``Solution.q`` is not read (it is computed lazily);
* mdpsolver: every timed solve runs on a freshly built model, because a model
  warm-starts from its previous solution (a second ``solve`` on the same model
  only re-checks the answer; that time is reported as ``warm_seconds`` and never
  used in ``ratio``). Model construction (``model()`` + ``mdp(...)``) is timed
  separately as ``build_seconds``; the one-off conversion to nested lists as
  ``to_list_seconds``.

Masked actions are given to mdpsolver as copies of the state's first valid
action and terminal states as zero-reward self-loops, which leaves V* unchanged.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import numpy as np

from av_clpf.core.mdp import TabularMDP, random_sparse_mdp
from av_clpf.core.solvers import SOLVERS
from av_clpf.errors import InputError
from av_clpf.experiments.domains import EVAL_EPISODES as DOMAIN_EVAL_EPISODES

if TYPE_CHECKING:
    from av_clpf.core.config import TrainConfig

RANDOM_SHAPE = (80_000, 16, 3)
"""States, actions and successors of the random sparse MDP."""
_ITERATIONS = re.compile(rb"Solution found in (\d+) iterations")


def _median_time(fn: Callable[[], object], repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


@contextlib.contextmanager
def _capture_stdout_fd() -> Iterator[list[bytes]]:
    """Capture what C++ code writes to file descriptor 1 (mdpsolver's verbose log).

    Where that is not possible the log goes to stdout and nothing is captured.
    """
    captured: list[bytes] = []
    try:
        libc = ctypes.CDLL(None)
        sys.stdout.flush()
        libc.fflush(None)
        saved = os.dup(1)
    except (OSError, AttributeError, ValueError):
        yield captured
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            yield captured
        finally:
            libc.fflush(None)
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            captured.append(tmp.read())


def _mdpsolver_lists(mdp: TabularMDP) -> tuple[list, list, list]:
    """Rewards, probabilities and successor columns as mdpsolver's nested lists."""
    succ = mdp.transitions.successors.copy()
    prob = mdp.transitions.probabilities.copy()
    rewards = mdp.rewards.astype(np.float64, copy=True)
    if mdp.has_masked_actions:
        first = mdp.action_mask.argmax(axis=1)
        s, a = np.nonzero(~mdp.action_mask)
        succ[s, a] = succ[s, first[s]]
        prob[s, a] = prob[s, first[s]]
        rewards[s, a] = rewards[s, first[s]]
    if mdp.has_terminal:
        term = np.flatnonzero(mdp.terminal)
        succ[term] = term[:, None, None]
        prob[term] = 0.0
        prob[term, :, 0] = 1.0
        rewards[term] = 0.0
    return rewards.tolist(), prob.tolist(), succ.tolist()


def _bench_ours(mdp: TabularMDP, tol: float, repeats: int) -> list[dict]:
    rows = []
    for method, fn in SOLVERS.items():
        fn(mdp, tol=tol)  # warm-up: numba compilation / cache load stays out of the timing
        seconds, sol = _median_time(lambda fn=fn: fn(mdp, tol=tol), repeats)
        rows.append(
            {
                "solver": f"av_clpf:{method}",
                "seconds": seconds,
                "iterations": sol.iterations,
                "values": sol.values,
                "policy": sol.policy,
            }
        )
    return rows


def _bench_mdpsolver(
    mdpsolver: object, mdp: TabularMDP, tol: float, repeats: int
) -> tuple[list[dict], float]:
    t0 = time.perf_counter()
    rewards, prob, succ = _mdpsolver_lists(mdp)
    to_list = time.perf_counter() - t0
    rows = []
    for algorithm in ("mpi", "pi", "vi"):
        for parallel in (True, False):
            builds, times, iterations, model = [], [], None, None
            for rep in range(repeats):
                t0 = time.perf_counter()
                model = mdpsolver.model()
                model.mdp(discount=mdp.discount, rewards=rewards, tranMatProbs=prob, tranMatColumns=succ)
                builds.append(time.perf_counter() - t0)
                # The first repeat logs (a few lines) so that we learn the iteration count.
                log = _capture_stdout_fd() if rep == 0 else contextlib.nullcontext([])
                with log as captured:
                    t0 = time.perf_counter()
                    model.solve(algorithm=algorithm, tolerance=tol, parallel=parallel, verbose=rep == 0)
                    times.append(time.perf_counter() - t0)
                found = _ITERATIONS.search(b"".join(captured))
                iterations = int(found.group(1)) if found else iterations
            values = np.array(model.getValueVector())
            policy = np.array(model.getPolicy())
            t0 = time.perf_counter()
            model.solve(algorithm=algorithm, tolerance=tol, parallel=parallel)
            warm = time.perf_counter() - t0
            rows.append(
                {
                    "solver": f"mdpsolver:{algorithm}{'' if parallel else ' (serial)'}",
                    "seconds": float(np.median(times)),
                    "iterations": iterations,
                    "values": values,
                    "policy": policy,
                    "build_seconds": float(np.median(builds)),
                    "warm_seconds": warm,
                }
            )
    return rows, to_list


def run_solver_bench(
    box_mdp: TabularMDP | None = None, repeats: int = 5, seed: int = 0, tol: float = 1e-6
) -> dict:
    """Time our solvers and every mdpsolver algorithm side by side.

    Args:
        box_mdp: The box-pushing MDP; by default ``gridworld.load_environment("train").mdp``
            (skipped with a note if gridworld cannot be imported).
        repeats: Timed runs per solver (the median is reported).
        seed: Seed of the random sparse MDP (80,000 states x 16 actions x 3 successors).
        tol: Solver tolerance for both libraries.

    Returns:
        ``{"tol", "repeats", "notes", "mdps": {name: {"shape", "discount", "rows", "ratio",
        "max_value_diff", "fastest", "to_list_seconds"}}}`` where each row has ``solver``,
        ``seconds``, ``iterations`` (and for mdpsolver ``build_seconds``, ``warm_seconds``),
        ``ratio`` is our fastest over mdpsolver's fastest median and ``max_value_diff`` is
        max |V_ours - V_mdpsolver| between those two.

    Raises:
        InputError: If mdpsolver is not installed.
    """
    try:
        import mdpsolver
    except ImportError:
        raise InputError("mdpsolver is not installed: pip install 'av-clpf[bench]'") from None
    notes: list[str] = []
    mdps: dict[str, TabularMDP] = {}
    if box_mdp is None:
        try:
            from gridworld import load_environment

            box_mdp = load_environment("train").mdp
        except ImportError as exc:
            notes.append(f"box-pushing skipped: cannot import gridworld ({exc})")
    if box_mdp is not None:
        mdps["box-pushing"] = box_mdp
    mdps["random-80k"] = random_sparse_mdp(*RANDOM_SHAPE, np.random.default_rng(seed), discount=0.99)
    result: dict = {"tol": tol, "repeats": repeats, "notes": notes, "mdps": {}}
    for name, mdp in mdps.items():
        ours = _bench_ours(mdp, tol, repeats)
        theirs, to_list = _bench_mdpsolver(mdpsolver, mdp, tol, repeats)
        best_ours = min(ours, key=lambda r: r["seconds"])
        best_theirs = min(theirs, key=lambda r: r["seconds"])
        result["mdps"][name] = {
            "shape": tuple(int(x) for x in mdp.transitions.successors.shape),
            "discount": float(mdp.discount),
            "rows": [{k: v for k, v in r.items() if k not in ("values", "policy")} for r in ours + theirs],
            "fastest": (best_ours["solver"], best_theirs["solver"]),
            "ratio": best_ours["seconds"] / best_theirs["seconds"],
            "max_value_diff": float(np.abs(best_ours["values"] - best_theirs["values"]).max()),
            "to_list_seconds": to_list,
        }
    return result


def format_solver_bench(result: dict) -> str:
    """A small aligned table per MDP, then the ratio and value agreement."""
    lines = [f"solver benchmark: tol {result['tol']:g}, median of {result['repeats']} runs"]
    lines += [f"note: {n}" for n in result["notes"]]
    for name, entry in result["mdps"].items():
        s, a, k = entry["shape"]
        lines.append("")
        lines.append(f"{name}: {s} states x {a} actions x {k} successors, discount {entry['discount']:g}")
        header = f"  {'solver':<28} {'seconds':>9} {'iters':>6} {'build s':>8} {'warm s':>8}"
        lines.append(header)
        lines.append("  " + "-" * (len(header) - 2))
        for r in entry["rows"]:
            it = "-" if r["iterations"] is None else str(r["iterations"])
            build = f"{r['build_seconds']:8.3f}" if "build_seconds" in r else f"{'':8}"
            warm = f"{r['warm_seconds']:8.3f}" if "warm_seconds" in r else f"{'':8}"
            lines.append(f"  {r['solver']:<28} {r['seconds']:9.4f} {it:>6} {build} {warm}")
        ours, theirs = entry["fastest"]
        lines.append(
            f"  ratio {ours} / {theirs} = {entry['ratio']:.3f}; "
            f"max |V diff| = {entry['max_value_diff']:.2e}; lists built in {entry['to_list_seconds']:.2f} s"
        )
    lines.append("")
    lines.append("mdpsolver re-solving the same model warm-starts ('warm s'); timed solves use fresh models.")
    return "\n".join(lines)


# -- end-to-end cost: training epochs, evaluation episodes, the largest network ------------------

E2E_AGENT = "U(1,4)"
"""The learning agent whose training epochs are timed (a proactive agent of Tables I and II)."""
E2E_EPOCHS = 3
"""Training epochs timed per domain (seconds per epoch grow with the data D, so this is early-epoch cost)."""
EVAL_EPISODES = DOMAIN_EVAL_EPISODES
"""Evaluation episodes timed per env, as in Table II; times are reported per 10,000 episodes."""
PER_EPISODES = 10_000
"""Evaluation times are scaled to this many episodes."""


def tiny_train_config() -> TrainConfig:
    """A very small training budget for smoke tests of :func:`run_e2e_bench`."""
    from av_clpf.core.config import LearnerConfig, TrainConfig

    return TrainConfig(
        epochs=1, episodes_per_epoch=20, learner=LearnerConfig(steps_per_epoch=5, ensemble_size=2)
    )


def largest_av_network() -> tuple[str, dict[str, int], dict[str, float]]:
    """The bundled AV scenario with the most states, the state count of each and its build time [s].

    Each network is built once here, so the build times are first (uncached) builds.
    """
    from av_clpf.experiments.domains import load_environment
    from av_clpf.scenarios import bundled

    counts, builds = {}, {}
    for name in bundled("av"):
        t0 = time.perf_counter()
        counts[name] = int(load_environment("av", name).mdp.num_states)
        builds[name] = time.perf_counter() - t0
    if not counts:
        raise InputError("no bundled AV scenarios (scenarios/av/*.toml)")
    return max(counts, key=lambda n: (counts[n], n)), counts, builds


def run_e2e_bench(
    domains: tuple[str, ...] = ("box-pushing", "av"),
    *,
    agent: str = E2E_AGENT,
    epochs: int = E2E_EPOCHS,
    episodes: int = EVAL_EPISODES,
    seed: int = 0,
    train_config: TrainConfig | None = None,
    network: bool = True,
    repeats: int = 3,
    cells: bool = True,
    cold_numba: bool = False,
) -> dict:
    """Time the pipeline end to end, so that regressions show.

    With ``cells``, first one cell of the paper sweep per domain (``agent``, with E) in a fresh
    process, phase by phase (:func:`profile_cell`: start-up and imports, numba, feedback
    collection, occupancy weights, fitting, the MOMDP and deployment solves, evaluation,
    writing); ``cold_numba`` compiles numba from scratch there.

    Per domain (:func:`time_domain`): Algorithm 1 on the bundled training scenario (seconds per
    epoch, with the per-epoch times), and per env (train and tests) the deployment LMDP solve and
    ``episodes`` vectorized evaluation episodes (:func:`av_clpf.core.evaluation.rollout`),
    scaled to seconds per 10,000. With ``network``, the MDP build and solve time on the
    largest bundled AV network (:func:`time_largest_network`).

    Args:
        domains: Domains to time.
        agent: The learning agent to train.
        epochs: Training epochs (ignored when ``train_config`` is given).
        episodes: Evaluation episodes per env.
        seed: Training and evaluation seed.
        train_config: A full :class:`~av_clpf.core.config.TrainConfig` (default: the paper's,
            with ``epochs``).
        network: Also time the largest AV network.
        repeats: Solves timed on that network.
        cells: Profile one paper-sweep cell per domain (seconds per phase).
        cold_numba: Profile those cells with an empty numba cache.

    Returns:
        ``{"agent", "episodes", "domains": {domain: {"train_env", "states", "epochs",
        "train_seconds", "train_seconds_per_epoch", "epoch_seconds", "deploy_solve_seconds":
        {env: s}, "eval_seconds_per_10k": {env: s}}}, "network": {...} | None}``.
    """
    from av_clpf.core.config import TrainConfig as Config

    cfg = train_config or Config(epochs=epochs)
    result: dict = {"agent": agent, "episodes": episodes, "seed": seed, "domains": {}, "network": None}
    if cells:
        result["cells"] = {
            d: profile_cell(cell_key(d, agent, seed=seed, episodes=episodes), cold_numba=cold_numba)
            for d in domains
        }
    for domain in domains:
        result["domains"][domain] = time_domain(domain, agent, cfg, episodes=episodes, seed=seed)
    if network:
        result["network"] = time_largest_network(repeats)
    return result


def time_domain(domain: str, agent: str, cfg: TrainConfig, *, episodes: int, seed: int) -> dict:
    """One domain's entry of :func:`run_e2e_bench`: train on the bundled training scenario, then
    deploy and evaluate on every bundled scenario."""
    from av_clpf.core.config import DeployConfig
    from av_clpf.core.deployment import deployment_policy
    from av_clpf.core.evaluation import rollout
    from av_clpf.core.solvers import solve
    from av_clpf.core.training import predict_constraints, train_agent
    from av_clpf.experiments.deploying import env_rng
    from av_clpf.experiments.domains import load_environment, spec

    d = spec(domain)
    human = d.human()
    env = load_environment(domain, d.train, human=human)
    solve(env.mdp)  # warm-up: numba compilation / cache load stays out of the timing
    t0 = time.perf_counter()
    trained = train_agent(env, agent, human, cfg, seed, progress=False)
    train_seconds = time.perf_counter() - t0
    entry: dict = {
        "train_env": d.train,
        "states": int(env.mdp.num_states),
        "actions": int(env.mdp.num_actions),
        "epochs": cfg.epochs,
        "train_seconds": train_seconds,
        "train_seconds_per_epoch": train_seconds / max(cfg.epochs, 1),
        "epoch_seconds": [float(m["seconds"]) for m in trained.epochs],
        "deploy_solve_seconds": {},
        "eval_seconds_per_10k": {},
    }
    for name in (d.train, *d.tests):
        test_env = load_environment(domain, name, human=human)
        t0 = time.perf_counter()
        policy = deployment_policy(
            test_env.mdp, predict_constraints(trained.ensemble, test_env), DeployConfig()
        )
        entry["deploy_solve_seconds"][name] = time.perf_counter() - t0
        t0 = time.perf_counter()
        rollout(test_env, policy, episodes, env_rng(seed, test_env.name))
        entry["eval_seconds_per_10k"][name] = (time.perf_counter() - t0) * PER_EPISODES / episodes
    return entry


def time_largest_network(repeats: int) -> dict:
    """MDP build and solve time on the largest bundled AV network (median of ``repeats`` solves,
    after an untimed warm-up)."""
    from av_clpf.core.solvers import solve
    from av_clpf.experiments.domains import load_environment

    name, counts, builds = largest_av_network()
    env = load_environment("av", name)
    solve(env.mdp)  # warm-up
    seconds, sol = _median_time(lambda: solve(env.mdp), repeats)
    return {
        "scenario": name,
        "states": counts,
        "shape": tuple(int(x) for x in env.mdp.transitions.successors.shape),
        "build_seconds": builds[name],
        "solve_seconds": seconds,
        "iterations": sol.iterations,
        "repeats": repeats,
    }


# -- one cell, phase by phase (where a cell's seconds go) --------------------------------------

PHASES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("feedback: human look-ahead", ("av_clpf.core.human:SimulatedHuman.intervention_probability",)),
    ("feedback: episodes", ("av_clpf.core.training:collect_feedback",)),
    (
        "D: occupancy weights (eq. 8)",
        ("av_clpf.core.feedback:FeedbackData.add", "av_clpf.core.feedback:FeedbackData.assemble"),
    ),
    ("model fitting", ("av_clpf.core.ensemble:ConstraintEnsemble.fit",)),
    (
        "epoch scores (I, C)",
        (
            "av_clpf.core.ensemble:ConstraintEnsemble.intervention_probability",
            "av_clpf.core.training:predict_constraints",
            "av_clpf.core.training:constraint_scores",
        ),
    ),
    ("training reward R^T", ("av_clpf.core.training:training_reward",)),
    (
        "MOMDP solve",
        (
            "av_clpf.core.training:solve",  # pi_0 before it was cached on the environment
            "av_clpf.core.solvers:solve",
            "av_clpf.core.training:TrainingPlanner.policy",
        ),
    ),
    ("environment load", ("av_clpf.experiments.study:load_environment",)),
    ("deployment solve", ("av_clpf.experiments.study:deployment_policy",)),
    ("evaluation episodes", ("av_clpf.experiments.study:rollout",)),
    ("exact evaluation", ("av_clpf.experiments.study:exact_evaluation",)),
    (
        "evaluation scores",
        (
            "av_clpf.experiments.study:agent_constraints",
            "av_clpf.experiments.study:minimum_violations",
            "av_clpf.experiments.study:constraint_scores",
        ),
    ),
    ("writing", ("av_clpf.experiments.study:save_run", "av_clpf.experiments.batch.cells:write_cell")),
)
"""Phases of one batch cell and the functions whose time (exclusive of nested phases) they get;
a name missing from the tree is skipped. The rest of the cell is ``other``."""


class _PhaseClock:
    """Exclusive wall time per phase: a nested phase's time is taken out of its caller's."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stack: list[list] = []

    def wrap(self, phase: str, fn: Callable) -> Callable:
        import functools

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            frame = [phase, time.perf_counter(), 0.0]
            self._stack.append(frame)
            try:
                return fn(*args, **kwargs)
            finally:
                self._stack.pop()
                took = time.perf_counter() - frame[1]
                self.seconds[phase] = self.seconds.get(phase, 0.0) + took - frame[2]
                if self._stack:
                    self._stack[-1][2] += took

        return timed


@contextlib.contextmanager
def _phase_wrappers(clock: _PhaseClock) -> Iterator[None]:
    """Patch every function of :data:`PHASES` with ``clock``'s timer; restore them on exit."""
    import importlib

    undo = []
    for phase, names in PHASES:
        for name in names:
            module_name, _, attr = name.partition(":")
            owner = importlib.import_module(module_name)
            *path, leaf = attr.split(".")
            for part in path:
                owner = getattr(owner, part, None)
            if owner is None:
                continue
            fn = owner.__dict__.get(leaf) if isinstance(owner, type) else getattr(owner, leaf, None)
            if fn is None:
                continue
            undo.append((owner, leaf, fn))
            setattr(owner, leaf, clock.wrap(phase, fn))
    try:
        yield
    finally:
        for owner, leaf, fn in reversed(undo):
            setattr(owner, leaf, fn)


def warm_numba() -> float:
    """Call every numba kernel once on a tiny MDP and a tiny occupancy, serial and parallel
    builds (compile, or load the on-disk cache); returns the seconds it took."""
    from av_clpf.core import warmup

    t0 = time.perf_counter()
    for parallel in (False, True):
        for _, unit in warmup.WARM_UNITS:
            unit(parallel)
    return time.perf_counter() - t0


def profile_cell_inline(key: dict, out: str) -> dict:
    """Compute one batch cell here (``compute_cell``, then ``write_cell`` into ``out``) with the
    functions of :data:`PHASES` timed; numba is warmed first and timed on its own."""
    import av_clpf.experiments.batch.cells as cells

    numba_seconds = warm_numba()
    clock = _PhaseClock()
    t0 = time.perf_counter()
    with _phase_wrappers(clock):
        outcome = cells.compute_cell(key)
        cells.write_cell(out, outcome)  # the patched (timed) one
    total = time.perf_counter() - t0
    if outcome["cell"]["status"] != "ok":
        raise RuntimeError(f"profiled cell failed: {outcome['cell']['error']}")
    phases = {name: clock.seconds.get(name, 0.0) for name, _ in PHASES if name in clock.seconds}
    phases["other"] = total - sum(phases.values())
    return {"numba_seconds": numba_seconds, "cell_seconds": total, "phases": phases}


_CHILD = """
import time, json, sys
t0 = time.perf_counter()
import torch
t1 = time.perf_counter()
import numba
t2 = time.perf_counter()
import av_clpf.experiments.batch.cells, av_clpf.experiments.study
from av_clpf.experiments import bench, pool
t3 = time.perf_counter()
pool._one_core()  # as a pool worker runs its cells
out = bench.profile_cell_inline(json.loads(sys.argv[1]), sys.argv[2])
out["imports"] = {"torch": t1 - t0, "numba": t2 - t1, "av_clpf": t3 - t2}
out["in_process_seconds"] = time.perf_counter() - t0
print("PROFILE " + json.dumps(out))
"""


def cell_key(
    domain: str, agent: str, *, seed: int = 0, epochs: int | None = None, episodes: int = EVAL_EPISODES
) -> dict:
    """The key of the paper sweep's cell of ``agent`` in ``domain`` (with E), as a dict."""
    from av_clpf.experiments.batch.cells import CellKey
    from av_clpf.experiments.domains import spec
    from av_clpf.experiments.study import env_keys

    d = spec(domain)
    tests = (*d.tests, *d.arrival_tests)
    human = d.human()
    return CellKey(
        domain,
        d.train,
        tests,
        env_keys(domain, (d.train, *tests)),
        agent,
        human.eps,
        human.horizon,
        human.beta,
        seed,
        True,
        d.epochs if epochs is None else epochs,
        episodes,
    ).to_dict()


def profile_cell(key: dict, *, cold_numba: bool = False) -> dict:
    """Profile one cell in a fresh ``python`` process, as a pool worker would run it: interpreter
    start-up, imports (torch, numba, av_clpf), numba compile or cache load, and the cell's phases.

    Args:
        key: The cell key (:func:`cell_key`).
        cold_numba: Compile numba from scratch (an empty ``NUMBA_CACHE_DIR``), as in a fresh
            install, instead of loading the on-disk cache.
    """
    import json
    import subprocess

    env = dict(os.environ)
    with tempfile.TemporaryDirectory(prefix="av-clpf-profile-") as tmp:
        if cold_numba:
            env["NUMBA_CACHE_DIR"] = os.path.join(tmp, "numba")
        t0 = time.perf_counter()
        p = subprocess.run(
            [sys.executable, "-c", _CHILD, json.dumps(key), os.path.join(tmp, "out")],
            capture_output=True,
            text=True,
            env=env,
        )
        wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"profiled cell failed:\n{p.stderr[-2000:]}")
    line = next(x for x in p.stdout.splitlines() if x.startswith("PROFILE "))
    out = json.loads(line[len("PROFILE ") :])
    out["interpreter_seconds"] = wall - out["in_process_seconds"]
    out["wall_seconds"] = wall
    out["key"] = key
    out["cold_numba"] = cold_numba
    return out


def format_cell_profile(domain: str, prof: dict) -> str:
    """One cell's seconds per phase, start-up included, largest first within each group."""
    key = prof["key"]
    imports = prof["imports"]
    numba = "numba " + ("compile" if prof["cold_numba"] else "cache load")
    lines = [
        f"{domain} cell: {key['agent']}, {key['epochs']} epochs x {key['supervised']} supervised episodes, "
        f"{key['episodes']} evaluation episodes x {len(key['env_keys'])} envs; "
        f"wall {prof['wall_seconds']:.2f} s",
        f"  {'interpreter start-up':<32} {prof['interpreter_seconds']:8.2f}",
        f"  {'imports: torch':<32} {imports['torch']:8.2f}",
        f"  {'imports: numba':<32} {imports['numba']:8.2f}",
        f"  {'imports: av_clpf':<32} {imports['av_clpf']:8.2f}",
        f"  {numba:<32} {prof['numba_seconds']:8.2f}",
    ]
    for name, s in sorted(prof["phases"].items(), key=lambda kv: -kv[1]):
        lines.append(f"  {name:<32} {s:8.2f}")
    return "\n".join(lines)


def format_e2e_bench(result: dict) -> str:
    """Seconds per training epoch, per 10,000 evaluation episodes, and the network solve."""
    lines = [f"end-to-end cost: agent {result['agent']}, evaluation of {result['episodes']} episodes per env"]
    for domain, prof in result.get("cells", {}).items():
        lines += ["", format_cell_profile(domain, prof)]
    for domain, e in result["domains"].items():
        per_epoch = ", ".join(f"{s:.2f}" for s in e["epoch_seconds"])
        lines += [
            "",
            f"{domain}: {e['states']} states x {e['actions']} actions on `{e['train_env']}`",
            f"  training: {e['train_seconds_per_epoch']:.2f} s/epoch over {e['epochs']} epochs ({per_epoch})",
            f"  {'env':<10} {'deploy solve s':>14} {'s per 10k episodes':>19}",
        ]
        for env, s in e["eval_seconds_per_10k"].items():
            lines.append(f"  {env:<10} {e['deploy_solve_seconds'][env]:14.3f} {s:19.3f}")
    n = result.get("network")
    if n:
        s, a, k = n["shape"]
        sizes = ", ".join(f"{k_}={v}" for k_, v in n["states"].items())
        lines += [
            "",
            f"largest AV network `{n['scenario']}` ({sizes} states): {s} x {a} x {k}",
            f"  build {n['build_seconds']:.2f} s; solve {n['solve_seconds']:.3f} s "
            f"(median of {n['repeats']}, {n['iterations']} iterations)",
        ]
    return "\n".join(lines)
