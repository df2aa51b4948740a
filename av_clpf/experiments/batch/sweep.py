"""Sweep files: the grid of a batch, as TOML.

A sweep names domains, scenarios (train and tests), agents, the simulated human's parameters
(eps, h, beta) and seeds; their product is the set of *cells* (one trained and evaluated agent
each). An example (the bundled ones are ``scenarios/sweeps/*.toml``)::

    name = "smoke"            # optional (default: the file stem)
    seeds = [0, 1]            # a list, or an int N meaning 0..N-1
    episodes = 2000           # evaluation episodes per env (default 10000)
    exploration = [true]      # [true, false] adds the Table III ablation (w_E = 0); default [true]
    supervised = [100]        # supervised episodes per epoch (Algorithm 1's K, the feedback budget)
    learner = ["default"]     # "default" and/or "paper" (eqs. 7-16 as the paper writes them)
    worlds = []               # AV cells also drive their deployment in "highway-env" and/or "sumo"
    world_episodes = 100      # episodes per env and world (Table II in the worlds)
    cautions = []             # each cell also deploys with DeployConfig(caution=...) for these
                              # ("quantile"), beside the default "mean" (Table II cautious)
    epochs = 3                # training epochs: an int for every domain, or a table:
    # [epochs]                #   box-pushing = 10
    #                         #   av = 20           (defaults: box-pushing 10, av 20, as Table I)

    [human]                   # the human grid H = <eps, h, beta>; scalars or lists
    eps = [0.1]               # in (0, 1]
    horizon = ["default"]     # "default" = the domain's true horizon, an int k (= "H=k")
                              # or a prior string such as "U(2,4)"
    beta = [1.0]              # > 0; an entry may itself be a list: [1.0, [0.5, 2.0]] is two
                              # humans, the second averaging beta 0.5 and 2 (eq. 5)

    [[scenarios]]             # one entry per (domain, train, tests) group
    domain = "box-pushing"    # box-pushing | av
    train = "train"           # bundled name or file path (default: the bundled train scenario)
    tests = ["test1"]         # default: the bundled tests; [] evaluates on train only
    agents = ["reactive", "U(1,4)"]
    # epochs = 5              # optional: overrides the top-level epochs for this group
    # [scenarios.human]       # optional: replaces the listed keys of [human] for this group

Every key is checked; unknown keys, wrong types and bad values raise :class:`InputError`
naming the file and the key. Scenario paths (:func:`av_clpf.scenarios.looks_like_path`: a suffix,
a slash, or a file beside the sweep) are resolved relative to the sweep file; bundled names stay
names.

Cells come in *product order*: scenario groups (file order) x eps x horizon x beta x
exploration x supervised x learner x agents x seeds; a cell that two groups share (overlapping
grids) is run once. The baselines ``ignorant`` and ``oracle`` do not train, so the exploration,
supervised and learner axes collapse for them (one cell, with the first value of each).
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from av_clpf.core.agents import BASELINES, agent_prior
from av_clpf.core.config import CAUTIONS
from av_clpf.core.priors import parse_prior
from av_clpf.errors import InputError
from av_clpf.experiments.batch.cells import LEARNERS, SUPERVISED_EPISODES, WORLD_EPISODES, WORLDS, CellKey
from av_clpf.experiments.domains import EVAL_EPISODES
from av_clpf.files import toml_value
from av_clpf.scenarios import DOMAINS, looks_like_path, resolve

FORMAT = 1
"""Version of the normalized sweep dict (``DIR/sweep.json``)."""

DEFAULT_EPISODES = EVAL_EPISODES
"""Evaluation episodes per env when the sweep does not say (Table II)."""
DEFAULT_HORIZON = "default"
"""The horizon entry that stands for the domain's true horizon
(:attr:`~av_clpf.experiments.domains.DomainSpec.true_horizon`)."""

_TOP_KEYS = (
    "name",
    "seeds",
    "episodes",
    "exploration",
    "supervised",
    "learner",
    "worlds",
    "world_episodes",
    "cautions",
    "epochs",
    "human",
    "scenarios",
)
_GROUP_KEYS = ("domain", "train", "tests", "agents", "epochs", "human")
_HUMAN_KEYS = ("eps", "horizon", "beta")


@dataclass(frozen=True)
class HumanGrid:
    """The simulated human's parameter grid H = <eps, h, beta> (eqs. 3-5)."""

    eps: tuple[float, ...] = (0.1,)
    """Observer noise values eps in (0, 1] (eq. 3) [probability]."""
    horizon: tuple[str, ...] = (DEFAULT_HORIZON,)
    """True horizons: ``default``, ``H=k`` or prior strings (eq. 5) [state-action pairs]."""
    beta: tuple[tuple[float, ...], ...] = ((1.0,),)
    """Intervention temperatures; each entry is a tuple averaged over (eq. 5) [1/violation]."""

    def to_dict(self) -> dict:
        return {"eps": list(self.eps), "horizon": list(self.horizon), "beta": [list(b) for b in self.beta]}


@dataclass(frozen=True)
class ScenarioGroup:
    """One ``[[scenarios]]`` entry: a domain, where to train, where to test, and which agents."""

    domain: str
    """``box-pushing`` or ``av``."""
    train: str
    """Training scenario: a bundled name or an absolute file path."""
    tests: tuple[str, ...]
    """Test scenarios (bundled names or absolute paths); evaluation is on train and these."""
    env_keys: tuple[str, ...]
    """Result keys of train and tests (``av_clpf.experiments.study.env_keys``)."""
    agents: tuple[str, ...]
    """Agent keys (``av_clpf.core.agents``)."""
    epochs: int | None = None
    """Training epochs of this group; None means the sweep's epochs of the domain."""
    human: HumanGrid | None = None
    """This group's human grid; None means the sweep's."""

    def to_dict(self) -> dict:
        d: dict[str, Any] = {
            "domain": self.domain,
            "train": self.train,
            "tests": list(self.tests),
            "env_keys": list(self.env_keys),
            "agents": list(self.agents),
        }
        if self.epochs is not None:
            d["epochs"] = self.epochs
        if self.human is not None:
            d["human"] = self.human.to_dict()
        return d


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep file: the product of its axes is the set of cells."""

    name: str
    """Name of the sweep (progress lines, reports)."""
    seeds: tuple[int, ...]
    """Training and evaluation seeds, each >= 0."""
    episodes: int
    """Evaluation episodes per env [episodes]."""
    exploration: tuple[bool, ...]
    """Train with the exploration bonus E (True) and/or without it (False, Table III)."""
    epochs: tuple[tuple[str, int], ...]
    """Training epochs per domain, as (domain, epochs) pairs [Algorithm 1 iterations]."""
    groups: tuple[ScenarioGroup, ...]
    """The ``[[scenarios]]`` entries, in file order."""
    human: HumanGrid = field(default_factory=HumanGrid)
    """The human grid of groups without their own."""
    supervised: tuple[int, ...] = (SUPERVISED_EPISODES,)
    """Supervised episodes per training epoch, the feedback budget (Algorithm 1's K) [episodes]."""
    learner: tuple[str, ...] = ("default",)
    """Learners: ``default`` and/or ``paper`` (:data:`~av_clpf.experiments.batch.cells.LEARNERS`)."""
    worlds: tuple[str, ...] = ()
    """Continuous worlds the AV cells' deployments also drive in (Table II in the worlds)."""
    world_episodes: int = WORLD_EPISODES
    """Episodes per env and world [episodes]."""
    cautions: tuple[str, ...] = ()
    """Further deployments of every cell's agent, by :attr:`~av_clpf.core.config.DeployConfig.caution`
    (beside the default ``mean``): each env is also evaluated with ``DeployConfig(caution=c)``."""
    source: str = field(default="", compare=False)
    """The file it was read from (not part of the fingerprint)."""

    def __post_init__(self) -> None:
        # Checked here as well so that dataclasses.replace(sweep, seeds=...) is validated.
        where = self.source or "sweep"
        if not self.seeds:
            raise InputError(f"{where}: seeds: empty (the sweep has no cells)")
        if any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in self.seeds):
            raise InputError(f"{where}: seeds: expected integers >= 0, got {list(self.seeds)}")
        if len(set(self.seeds)) < len(self.seeds):
            raise InputError(f"{where}: seeds: duplicate values in {list(self.seeds)}")
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or self.episodes < 1:
            raise InputError(f"{where}: episodes: expected an integer >= 1, got {self.episodes!r}")
        if not self.exploration:
            raise InputError(f"{where}: exploration: empty (the sweep has no cells)")
        if not self.supervised or any(
            isinstance(k, bool) or not isinstance(k, int) or k < 1 for k in self.supervised
        ):
            raise InputError(f"{where}: supervised: expected integers >= 1, got {list(self.supervised)}")
        if not self.learner or any(x not in LEARNERS for x in self.learner):
            raise InputError(
                f"{where}: learner: expected some of {', '.join(LEARNERS)}, got {list(self.learner)}"
            )
        if not self.groups:
            raise InputError(f"{where}: scenarios: empty (the sweep has no cells)")
        if any(w not in WORLDS for w in self.worlds) or len(set(self.worlds)) < len(self.worlds):
            raise InputError(
                f"{where}: worlds: expected distinct ones of {', '.join(WORLDS)}, got {list(self.worlds)}"
            )
        if any(c not in CAUTIONS[1:] for c in self.cautions) or len(set(self.cautions)) < len(self.cautions):
            raise InputError(
                f"{where}: cautions: expected distinct ones of {', '.join(CAUTIONS[1:])}, "
                f"got {list(self.cautions)}"
            )
        if (
            isinstance(self.world_episodes, bool)
            or not isinstance(self.world_episodes, int)
            or self.world_episodes < 1
        ):
            raise InputError(
                f"{where}: world_episodes: expected an integer >= 1, got {self.world_episodes!r}"
            )

    @property
    def domains(self) -> tuple[str, ...]:
        """The domains of the sweep's groups, in file order."""
        return tuple(dict.fromkeys(g.domain for g in self.groups))

    def epochs_of(self, group: ScenarioGroup) -> int:
        """Training epochs of a group's cells."""
        return group.epochs if group.epochs is not None else dict(self.epochs)[group.domain]

    def _keys(self) -> Iterator[CellKey]:
        from av_clpf.experiments.domains import spec

        for g in self.groups:
            human = g.human or self.human
            for eps in human.eps:
                for h in human.horizon:
                    horizon = spec(g.domain).horizon if h == DEFAULT_HORIZON else h
                    for beta in human.beta:
                        settings = [
                            (explore, k, learner)
                            for explore in self.exploration
                            for k in self.supervised
                            for learner in self.learner
                        ]
                        for agent in g.agents:
                            # Baselines do not train: one cell, with the first setting.
                            for explore, k, learner in settings[:1] if agent in BASELINES else settings:
                                for seed in self.seeds:
                                    yield CellKey(
                                        domain=g.domain,
                                        train=g.train,
                                        tests=g.tests,
                                        env_keys=g.env_keys,
                                        agent=agent,
                                        eps=eps,
                                        horizon=horizon,
                                        beta=beta,
                                        seed=seed,
                                        exploration=explore or agent in BASELINES,
                                        epochs=self.epochs_of(g),
                                        episodes=self.episodes,
                                        supervised=k,
                                        learner=learner,
                                        worlds=self.worlds if g.domain == "av" else (),
                                        world_episodes=self.world_episodes if g.domain == "av" else 0,
                                        cautions=self.cautions,
                                    )

    def cells(self) -> list[CellKey]:
        """The cells in product order; a cell that two groups share is listed once (first place)."""
        seen: dict[str, CellKey] = {}
        for k in self._keys():
            seen.setdefault(k.id, k)
        if not seen:
            raise InputError(f"{self.source or 'sweep'}: the sweep has no cells")
        return list(seen.values())

    def to_dict(self) -> dict:
        """The normalized sweep (every default filled in); its JSON is what the fingerprint hashes."""
        return {
            "format": FORMAT,
            "name": self.name,
            "seeds": list(self.seeds),
            "episodes": self.episodes,
            "exploration": list(self.exploration),
            "supervised": list(self.supervised),
            "learner": list(self.learner),
            **({"worlds": list(self.worlds), "world_episodes": self.world_episodes} if self.worlds else {}),
            **({"cautions": list(self.cautions)} if self.cautions else {}),
            "epochs": dict(self.epochs),
            "human": self.human.to_dict(),
            "scenarios": [g.to_dict() for g in self.groups],
        }

    @staticmethod
    def from_dict(data: dict, source: str = "sweep.json") -> Sweep:
        """Rebuild a sweep from :meth:`to_dict` (e.g. ``DIR/sweep.json``'s ``sweep``), re-validated.

        Use this rather than re-reading ``DIR/sweep.toml``, whose relative scenario paths refer
        to the original file's folder.
        """
        data = {k: v for k, v in data.items() if k != "format"}
        data["scenarios"] = [
            {k: v for k, v in g.items() if k != "env_keys"} for g in data.get("scenarios", [])
        ]
        return parse_sweep(data, source)

    @property
    def fingerprint(self) -> str:
        """sha256 of the canonical JSON of :meth:`to_dict`."""
        return _digest(self.to_dict())

    @property
    def family(self) -> str:
        """:meth:`fingerprint` without the seeds: sweeps that differ only in their seeds share it
        (a batch directory takes more seeds, or fewer, and keeps its finished cells)."""
        return family_of(self.to_dict())

    def to_toml(self) -> str:
        """The normalized sweep as a sweep file (used when the original text is not at hand)."""
        lines = [
            f"name = {toml_value(self.name)}",
            f"seeds = {toml_value(list(self.seeds))}",
            f"episodes = {self.episodes}",
            f"exploration = {toml_value(list(self.exploration))}",
            f"supervised = {toml_value(list(self.supervised))}",
            f"learner = {toml_value(list(self.learner))}",
            *(
                [f"worlds = {toml_value(list(self.worlds))}", f"world_episodes = {self.world_episodes}"]
                if self.worlds
                else []
            ),
            *([f"cautions = {toml_value(list(self.cautions))}"] if self.cautions else []),
            "",
            "[epochs]",
            *(f"{d} = {n}" for d, n in self.epochs),
            "",
            "[human]",
            *_human_toml(self.human),
        ]
        for g in self.groups:
            lines += [
                "",
                "[[scenarios]]",
                f"domain = {toml_value(g.domain)}",
                f"train = {toml_value(g.train)}",
                f"tests = {toml_value(list(g.tests))}",
                f"agents = {toml_value(list(g.agents))}",
            ]
            if g.epochs is not None:
                lines.append(f"epochs = {g.epochs}")
            if g.human is not None:
                lines += ["[scenarios.human]", *_human_toml(g.human)]
        return "\n".join(lines) + "\n"


def _human_toml(h: HumanGrid) -> list[str]:
    return [
        f"eps = {toml_value(list(h.eps))}",
        f"horizon = {toml_value(list(h.horizon))}",
        f"beta = {toml_value(h.beta)}",
    ]


# --- parsing ------------------------------------------------------------------------------------


class _Ctx:
    """Where in which file a value sits, for one-line error messages."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, msg: str) -> InputError:
        return InputError(f"{self.source}: {key}: {msg}")

    def table(self, data: Any, key: str, allowed: tuple[str, ...]) -> dict:
        if not isinstance(data, dict):
            raise self.fail(key, f"expected a table, got {_kind(data)}")
        unknown = [k for k in data if k not in allowed]
        if unknown:
            where = f"{key}.{unknown[0]}" if key else unknown[0]
            raise self.fail(where, f"unknown key (expected one of {', '.join(allowed)})")
        return data

    def list_of(self, value: Any, key: str, kind: type, *, scalar: bool = True) -> list:
        """A list of ``kind`` (a lone scalar counts as a one-element list when ``scalar``)."""
        if scalar and not isinstance(value, list):
            value = [value]
        if not isinstance(value, list):
            raise self.fail(key, f"expected a list, got {_kind(value)}")
        out = []
        for i, v in enumerate(value):
            if not _is(v, kind):
                raise self.fail(f"{key}[{i}]", f"expected {kind.__name__}, got {_kind(v)} {v!r}")
            out.append(kind(v))
        if not out:
            raise self.fail(key, "empty list (the sweep has no cells)")
        if len(set(map(repr, out))) < len(out):
            raise self.fail(key, f"duplicate values in {value}")
        return out


def _is(v: Any, kind: type) -> bool:
    if isinstance(v, bool):
        return kind is bool
    if kind is float:
        return isinstance(v, int | float)
    return isinstance(v, kind)


def _kind(v: Any) -> str:
    names = {dict: "a table", list: "a list", str: "a string", bool: "a boolean"}
    return names.get(type(v), type(v).__name__)


def _horizon(ctx: _Ctx, value: Any, key: str) -> str:
    if isinstance(value, bool) or not isinstance(value, int | str):
        raise ctx.fail(key, f"expected an integer or a prior string, got {_kind(value)} {value!r}")
    if value == DEFAULT_HORIZON:
        return DEFAULT_HORIZON
    try:
        prior = parse_prior(str(value))
    except InputError as err:
        raise ctx.fail(key, str(err)) from None
    return f"H={prior.text}" if prior.text.isdigit() else prior.text


def _human(ctx: _Ctx, data: Any, key: str, base: HumanGrid) -> HumanGrid:
    data = ctx.table(data, key, _HUMAN_KEYS)
    eps, horizon, beta = base.eps, base.horizon, base.beta
    if "eps" in data:
        eps = tuple(ctx.list_of(data["eps"], f"{key}.eps", float))
        for i, e in enumerate(eps):
            if not 0.0 < e <= 1.0:
                raise ctx.fail(f"{key}.eps[{i}]", f"eps must lie in (0, 1], got {e}")
    if "horizon" in data:
        raw = data["horizon"] if isinstance(data["horizon"], list) else [data["horizon"]]
        if not raw:
            raise ctx.fail(f"{key}.horizon", "empty list (the sweep has no cells)")
        horizon = tuple(_horizon(ctx, v, f"{key}.horizon[{i}]") for i, v in enumerate(raw))
        if len(set(horizon)) < len(horizon):
            raise ctx.fail(f"{key}.horizon", f"duplicate values in {raw}")
    if "beta" in data:
        raw = data["beta"] if isinstance(data["beta"], list) else [data["beta"]]
        if not raw:
            raise ctx.fail(f"{key}.beta", "empty list (the sweep has no cells)")
        entries = []
        for i, b in enumerate(raw):
            values = tuple(ctx.list_of(b, f"{key}.beta[{i}]", float))
            if any(v <= 0 for v in values):
                raise ctx.fail(f"{key}.beta[{i}]", f"beta must be > 0, got {b}")
            entries.append(values)
        if len(set(entries)) < len(entries):
            raise ctx.fail(f"{key}.beta", f"duplicate values in {raw}")
        beta = tuple(entries)
    return HumanGrid(eps, horizon, beta)


def _int(ctx: _Ctx, value: Any, key: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ctx.fail(key, f"expected an integer, got {_kind(value)} {value!r}")
    if value < minimum:
        raise ctx.fail(key, f"must be >= {minimum}, got {value}")
    return value


def _scenario(ctx: _Ctx, domain: str, value: Any, key: str, base: Path | None) -> str:
    if not isinstance(value, str) or not value:
        raise ctx.fail(key, f"expected a scenario name or path, got {_kind(value)} {value!r}")
    if looks_like_path(value, base):
        path = Path(value).expanduser()
        if not path.is_absolute() and base is not None:
            path = base / path
        value = str(path.resolve())
    try:
        resolve(domain, value)
    except InputError as err:
        raise ctx.fail(key, str(err)) from None
    return value


def _group(ctx: _Ctx, data: Any, i: int, base: Path | None) -> ScenarioGroup:
    from av_clpf.experiments.domains import spec
    from av_clpf.experiments.study import env_keys

    key = f"scenarios[{i}]"
    data = ctx.table(data, key, _GROUP_KEYS)
    if "domain" not in data:
        raise ctx.fail(f"{key}.domain", "missing (expected one of " + ", ".join(DOMAINS) + ")")
    domain = data["domain"]
    if domain not in DOMAINS:
        raise ctx.fail(f"{key}.domain", f"unknown domain {domain!r}; expected one of {', '.join(DOMAINS)}")
    train = _scenario(ctx, domain, data.get("train", spec(domain).train), f"{key}.train", base)
    raw_tests = data.get("tests", list(spec(domain).tests))
    if not isinstance(raw_tests, list):
        raise ctx.fail(f"{key}.tests", f"expected a list, got {_kind(raw_tests)}")
    tests = tuple(_scenario(ctx, domain, t, f"{key}.tests[{j}]", base) for j, t in enumerate(raw_tests))
    if "agents" not in data:
        raise ctx.fail(f"{key}.agents", "missing")
    agents = ctx.list_of(data["agents"], f"{key}.agents", str, scalar=False)
    for j, a in enumerate(agents):
        try:
            agent_prior(a)
        except InputError as err:
            raise ctx.fail(f"{key}.agents[{j}]", str(err)) from None
    try:
        keys = env_keys(domain, [train, *tests])
    except InputError as err:
        raise ctx.fail(key, str(err)) from None
    epochs = _int(ctx, data["epochs"], f"{key}.epochs", 0) if "epochs" in data else None
    return ScenarioGroup(domain, train, tests, keys, tuple(agents), epochs, None)


def _digest(data: dict) -> str:
    """sha256 of a dict's canonical JSON."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def family_of(sweep: dict) -> str:
    """:attr:`Sweep.family` of a normalized sweep dict (:meth:`Sweep.to_dict`, e.g. the one a
    batch directory's ``sweep.json`` holds)."""
    return _digest({k: v for k, v in sweep.items() if k != "seeds"})


def parse_sweep(data: dict, source: str, *, base: Path | None = None) -> Sweep:
    """Validate and normalize a sweep's TOML data.

    Args:
        data: the parsed TOML document.
        source: names the sweep in error messages (usually its path).
        base: folder that relative scenario paths are resolved against (default: the folder of
            ``source`` when it is a file, else the working directory).
    """
    ctx = _Ctx(source)
    if base is None and source and Path(source).is_file():
        base = Path(source).resolve().parent
    data = ctx.table(data, "", _TOP_KEYS)
    name = data.get("name", Path(source).stem if source else "sweep")
    if not isinstance(name, str) or not name.strip():
        raise ctx.fail("name", f"expected a non-empty string, got {_kind(name)} {name!r}")
    if "seeds" not in data:
        raise ctx.fail("seeds", "missing (a list of integers, or an int N meaning 0..N-1)")
    raw = data["seeds"]
    if isinstance(raw, int) and not isinstance(raw, bool):
        if raw < 1:
            raise ctx.fail("seeds", f"expected N >= 1 (seeds 0..N-1) or a list, got {raw} (no cells)")
        seeds = list(range(raw))
    else:
        seeds = ctx.list_of(raw, "seeds", int, scalar=False)
        for i, s in enumerate(seeds):
            if s < 0:
                raise ctx.fail(f"seeds[{i}]", f"must be >= 0, got {s}")
    episodes = _int(ctx, data.get("episodes", DEFAULT_EPISODES), "episodes", 1)
    exploration = ctx.list_of(data.get("exploration", [True]), "exploration", bool)
    supervised = ctx.list_of(data.get("supervised", [SUPERVISED_EPISODES]), "supervised", int)
    for i, k in enumerate(supervised):
        if k < 1:
            raise ctx.fail(f"supervised[{i}]", f"must be >= 1 (episodes per epoch), got {k}")
    learner = ctx.list_of(data.get("learner", ["default"]), "learner", str)
    for i, x in enumerate(learner):
        if x not in LEARNERS:
            raise ctx.fail(f"learner[{i}]", f"expected one of {', '.join(LEARNERS)}, got {x!r}")
    worlds = ctx.list_of(data["worlds"], "worlds", str) if data.get("worlds", []) != [] else []
    for i, w in enumerate(worlds):
        if w not in WORLDS:
            raise ctx.fail(f"worlds[{i}]", f"expected one of {', '.join(WORLDS)}, got {w!r}")
    world_episodes = _int(ctx, data.get("world_episodes", WORLD_EPISODES), "world_episodes", 1)
    cautions = ctx.list_of(data["cautions"], "cautions", str) if data.get("cautions", []) != [] else []
    for i, c in enumerate(cautions):
        if c not in CAUTIONS[1:]:
            raise ctx.fail(f"cautions[{i}]", f"expected one of {', '.join(CAUTIONS[1:])}, got {c!r}")
    from av_clpf.experiments.domains import DOMAINS as SPECS

    epochs = {d: s.epochs for d, s in SPECS.items()}
    if "epochs" in data:
        raw = data["epochs"]
        if isinstance(raw, dict):
            ctx.table(raw, "epochs", DOMAINS)
            for d, n in raw.items():
                epochs[d] = _int(ctx, n, f"epochs.{d}", 0)
        else:
            n = _int(ctx, raw, "epochs", 0)
            epochs = dict.fromkeys(DOMAINS, n)
    human = _human(ctx, data.get("human", {}), "human", HumanGrid())
    raw_groups = data.get("scenarios")
    if raw_groups is None:
        raise ctx.fail("scenarios", "missing (add at least one [[scenarios]] table)")
    if not isinstance(raw_groups, list):
        raise ctx.fail("scenarios", f"expected an array of tables ([[scenarios]]), got {_kind(raw_groups)}")
    if not raw_groups:
        raise ctx.fail("scenarios", "empty (the sweep has no cells)")
    groups = []
    for i, g in enumerate(raw_groups):
        group = _group(ctx, g, i, base)
        if isinstance(g, dict) and "human" in g:
            group = ScenarioGroup(
                group.domain,
                group.train,
                group.tests,
                group.env_keys,
                group.agents,
                group.epochs,
                _human(ctx, g["human"], f"scenarios[{i}].human", human),
            )
        groups.append(group)
    sweep = Sweep(
        name=name.strip(),
        seeds=tuple(seeds),
        episodes=episodes,
        exploration=tuple(exploration),
        supervised=tuple(supervised),
        learner=tuple(learner),
        worlds=tuple(worlds),
        world_episodes=world_episodes,
        cautions=tuple(cautions),
        epochs=tuple((d, epochs[d]) for d in DOMAINS),
        groups=tuple(groups),
        human=human,
        source=source,
    )
    return sweep


def load_sweep(path: str | os.PathLike[str]) -> Sweep:
    """Read and validate a sweep file; InputError ``"path: key: problem"`` on any problem."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(f"{path}: cannot read the sweep file ({err.strerror or err})") from None
    return parse_sweep(readtoml_value(text, str(path)), str(path), base=path.resolve().parent)


def readtoml_value(text: str, source: str) -> dict:
    """Parse TOML text; InputError naming the file, line and column."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise InputError(f"{source}: bad TOML: {err}") from None
