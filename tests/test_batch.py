"""The batch sweep engine: sweep parsing and its errors, cell ids, atomic cell files, resume
after Ctrl-C and SIGKILL, failing cells, and the Ray executor against the local one."""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from av_clpf import cli
from av_clpf.errors import InputError
from av_clpf.experiments import study as experiment
from av_clpf.experiments.batch import CellKey, Sweep, cell_id, load_cells, load_sweep, parse_sweep, run_batch
from av_clpf.experiments.batch import cells as cells_mod
from av_clpf.experiments.batch import runner as runner_mod
from av_clpf.files import LOCK_FILE
from av_clpf.scenarios import scenarios_root

REPO = Path(__file__).resolve().parents[1]
SWEEPS = scenarios_root() / "sweeps"

TINY = """\
name = "tiny"
seeds = [0, 1, 2]
episodes = 100
epochs = 3
[[scenarios]]
domain = "box-pushing"
train = "train"
tests = ["test1"]
agents = ["ignorant", "reactive", "U(1,4)"]
"""
"""9 cells of about a second each (6 learners, 3 baselines): the sweep of the resume, interruption
and Ray tests; long enough that an interruption after the first cell lands mid-run."""
N_TINY = 9

BASE = {
    "name": "t",
    "seeds": [0],
    "episodes": 10,
    "human": {"eps": [0.1], "horizon": ["default"], "beta": [1.0]},
    "scenarios": [{"domain": "box-pushing", "train": "train", "tests": ["test1"], "agents": ["reactive"]}],
}


def strip(obj):
    """A cell without its wall times, for comparing numbers."""
    if isinstance(obj, dict):
        return {k: strip(v) for k, v in obj.items() if k != "seconds"}
    if isinstance(obj, list):
        return [strip(v) for v in obj]
    return obj


def numbers(out: Path) -> dict[str, str]:
    return {c["id"]: json.dumps(strip(c), sort_keys=True) for c in load_cells(out)}


def mtimes(out: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}


def env() -> dict[str, str]:
    """Subprocess environment that finds this checkout whatever the install says."""
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("sweep") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def reference(tiny, tmp_path_factory) -> Path:
    """The tiny sweep, uninterrupted, inline in this process."""
    out = tmp_path_factory.mktemp("reference")
    r = run_batch(load_sweep(tiny), out, workers=1, sweep_text=tiny.read_text())
    assert (r.total, r.done, r.skipped, r.failed) == (N_TINY, N_TINY, 0, 0)
    return out


# --- sweep files ------------------------------------------------------------------------------


def test_bundled_sweeps_parse():
    smoke = load_sweep(SWEEPS / "smoke.toml")
    assert smoke.name == "smoke" and smoke.seeds == (0, 1) and smoke.domains == ("box-pushing", "av")
    assert {k.domain for k in smoke.cells()} == {"box-pushing", "av"} and len(smoke.cells()) == 8
    paper = load_sweep(SWEEPS / "paper.toml")
    cells = paper.cells()
    # per domain: 6 learning agents with and without E, 2 baselines once (exploration collapsed)
    assert len(cells) == 28 and {k.learner for k in cells} == {"default"}
    assert {(k.agent, k.exploration) for k in cells if k.agent in ("ignorant", "oracle")} == {
        ("ignorant", True),
        ("oracle", True),
    }
    assert {k.horizon for k in cells if k.domain == "av"} == {"H=4"}
    assert {k.epochs for k in cells if k.domain == "box-pushing"} == {10}
    # the paper's three test scenarios, then each domain's arrival test (issue 10)
    assert {(k.domain, k.env_keys) for k in cells} == {
        ("box-pushing", ("train", "test1", "test2", "test3", "unavoidable")),
        ("av", ("train", "test1", "test2", "test3", "bottleneck")),
    }
    assert {k.cautions for k in cells} == {()} and {k.worlds for k in cells} == {()}
    learners = load_sweep(SWEEPS / "learners.toml").cells()
    assert {k.learner for k in learners} == {"default", "paper"}
    assert {k.cautions for k in learners} == {("quantile",)}  # each cell also deployed cautiously
    worlds = load_sweep(SWEEPS / "worlds.toml").cells()
    assert {(k.worlds, k.world_episodes) for k in worlds} == {(("highway-env", "sumo"), 100)}
    budget = load_sweep(SWEEPS / "budget.toml")
    assert budget.seeds == tuple(range(10)) and budget.supervised == (5, 10, 25, 100)
    transfer = load_sweep(SWEEPS / "transfer.toml").cells()
    assert {(k.train, k.tests) for k in transfer} == {
        ("transfer-train", ("transfer-test", "transfer-rbl")),
        ("transfer-lights", ("transfer-test",)),
    }
    beyond = load_sweep(SWEEPS / "beyond.toml")
    keys = beyond.cells()
    assert beyond.seeds == (0, 1, 2, 3, 4)
    assert len({k.id for k in keys}) == len(keys)  # shared cells of overlapping groups run once
    assert {k.horizon for k in keys if k.domain == "av"} == {"H=2", "H=4", "H=6"}
    assert {k.eps for k in keys} == {0.05, 0.1, 0.2}


def test_product_order_defaults_and_replace():
    sweep = parse_sweep(
        {**BASE, "seeds": 2, "exploration": [True, False], "human": {"horizon": [2, "U(2,4)"]}}, "s.toml"
    )
    keys = sweep.cells()
    assert [(k.horizon, k.exploration, k.seed) for k in keys] == [
        ("H=2", True, 0),
        ("H=2", True, 1),
        ("H=2", False, 0),
        ("H=2", False, 1),
        ("U(2,4)", True, 0),
        ("U(2,4)", True, 1),
        ("U(2,4)", False, 0),
        ("U(2,4)", False, 1),
    ]
    assert keys[0].eps == 0.1 and keys[0].beta == (1.0,) and keys[0].epochs == 10
    three = dataclasses.replace(sweep, seeds=(0, 1, 2))
    assert len(three.cells()) == 12 and three.fingerprint != sweep.fingerprint
    other = parse_sweep(copy.deepcopy(BASE), "other.toml")
    assert other.fingerprint == parse_sweep(BASE, "s.toml").fingerprint  # the source is not hashed
    with pytest.raises(InputError, match="seeds: empty"):
        dataclasses.replace(sweep, seeds=())


def test_scenario_paths_are_relative_to_the_sweep_file(tmp_path):
    (tmp_path / "maps").mkdir()
    shutil.copy(scenarios_root() / "box-pushing" / "test2.map", tmp_path / "maps" / "mine.map")
    text = TINY.replace('tests = ["test1"]', 'tests = ["maps/mine.map"]')
    (tmp_path / "s.toml").write_text(text)
    key = load_sweep(tmp_path / "s.toml").cells()[0]
    assert key.train == "train"  # bundled names stay names
    assert key.tests == (str((tmp_path / "maps" / "mine.map").resolve()),)
    assert key.env_keys == ("train", "mine")


def _set(path: str, value):
    def edit(d: dict) -> None:
        *parents, last = path.split(".")
        for p in parents:
            d = d[int(p)] if p.isdigit() else d.setdefault(p, {})
        if value is KeyError:
            del d[last]
        else:
            d[last] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_set("seed", 1), "seed: unknown key"),
        (_set("scenarios.0.agent", "x"), r"scenarios\[0\]\.agent: unknown key"),
        (_set("human.gamma", 1.0), r"human\.gamma: unknown key"),
        (_set("epochs", {"boxpushing": 3}), r"epochs\.boxpushing: unknown key"),
        (_set("scenarios.0.human", {"eps": 0.2, "h": 3}), r"scenarios\[0\]\.human\.h: unknown key"),
        (_set("episodes", "many"), "episodes: expected an integer"),
        (_set("seeds", [0, "1"]), r"seeds\[1\]: expected int"),
        (_set("exploration", ["yes"]), r"exploration\[0\]: expected bool"),
        (_set("scenarios.0.tests", "test1"), r"scenarios\[0\]\.tests: expected a list"),
        (_set("scenarios", {"domain": "av"}), "scenarios: expected an array of tables"),
        (_set("scenarios.0.domain", "mars"), r"scenarios\[0\]\.domain: unknown domain 'mars'"),
        (_set("scenarios.0.domain", KeyError), r"scenarios\[0\]\.domain: missing"),
        (_set("scenarios.0.tests", ["test9"]), r"scenarios\[0\]\.tests\[0\]: unknown box-pushing scenario"),
        (_set("scenarios.0.train", "nowhere/x.map"), r"scenarios\[0\]\.train: .*no such scenario file"),
        (_set("scenarios.0.agents", ["reactive", "U(4,1)"]), r"scenarios\[0\]\.agents\[1\]: unknown agent"),
        (_set("human.eps", [0.0]), r"human\.eps\[0\]: eps must lie in \(0, 1\]"),
        (_set("human.eps", 1.5), r"human\.eps\[0\]: eps must lie"),
        (_set("human.beta", [-1.0]), r"human\.beta\[0\]: beta must be > 0"),
        (_set("human.beta", [[1.0, 0.0]]), r"human\.beta\[0\]: beta must be > 0"),
        (_set("human.horizon", ["U(3,1)"]), r"human\.horizon\[0\]: bad horizon prior"),
        (_set("human.horizon", [True]), r"human\.horizon\[0\]: expected an integer or a prior"),
        (_set("seeds", [-1]), r"seeds\[0\]: must be >= 0"),
        (_set("seeds", [1, 1]), "seeds: duplicate values"),
        (_set("episodes", -5), "episodes: must be >= 1"),
        (_set("epochs", -1), "epochs: must be >= 0"),
        (_set("seeds", []), "seeds: empty list"),
        (_set("seeds", 0), "seeds: expected N >= 1"),
        (_set("seeds", KeyError), "seeds: missing"),
        (_set("scenarios.0.agents", []), r"scenarios\[0\]\.agents: empty list"),
        (_set("human.eps", []), r"human\.eps: empty list"),
        (_set("exploration", []), "exploration: empty list"),
        (_set("scenarios", []), "scenarios: empty"),
        (_set("scenarios", KeyError), "scenarios: missing"),
        (_set("cautions", ["mean"]), r"cautions\[0\]: expected one of quantile"),
    ],
)
def test_sweep_errors(edit, message):
    data = copy.deepcopy(BASE)
    edit(data)
    with pytest.raises(InputError, match=r"^bad\.toml: " + message):
        parse_sweep(data, "bad.toml")


def test_bad_toml_and_missing_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("seeds = [0,\nname = 3\n")
    with pytest.raises(InputError, match=r"broken\.toml: bad TOML: .*line"):
        load_sweep(path)
    with pytest.raises(InputError, match=r"absent\.toml: cannot read"):
        load_sweep(tmp_path / "absent.toml")
    p = cli.main(["batch", str(path), "--out", str(tmp_path / "out")])
    assert p == 2


# --- cells ------------------------------------------------------------------------------------


def test_cell_id_is_a_pure_function_of_the_key():
    key = parse_sweep(BASE, "a.toml").cells()[0]
    d = key.to_dict()
    assert cell_id(json.loads(json.dumps(d))) == key.id == CellKey.from_dict(d).id
    for field, value in [("seed", 1), ("episodes", 11), ("exploration", False), ("epochs", 3)]:
        assert cell_id({**d, field: value}) != key.id
    assert cell_id({**d, "human": {**d["human"], "beta": [2.0]}}) != key.id
    assert key.id.startswith("box-pushing_reactive_h3_s0_")


def test_cautions_axis_adds_deployments_not_cells(tmp_path):
    """``cautions = ["quantile"]``: the same cells (no retraining), each also deployed cautiously;
    a key without cautions is what it was before the axis existed."""
    plain = parse_sweep(BASE, "a.toml").cells()
    cautious = parse_sweep({**BASE, "cautions": ["quantile"]}, "a.toml").cells()
    assert len(cautious) == len(plain) and cautious[0].cautions == ("quantile",)
    assert "cautions" not in plain[0].to_dict() and cautious[0].id != plain[0].id
    assert CellKey.from_dict(cautious[0].to_dict()) == cautious[0]
    key = {**cautious[0].to_dict(), "epochs": 1, "episodes": 20, "agent": "U(1,4)"}
    cell = cells_mod.compute_cell(key)["cell"]
    assert cell["status"] == "ok", cell["traceback"]
    result = cell["result"]
    assert set(result["deployments"]) == {"quantile"}
    assert set(result["deployments"]["quantile"]) == set(result["envs"]) == {"train", "test1"}
    # the default deployment's numbers do not depend on the extra one
    plain_key = {k: v for k, v in key.items() if k != "cautions"}
    assert cells_mod.compute_cell(plain_key)["cell"]["result"]["envs"] == result["envs"]


def test_a_changed_default_gives_new_cell_ids():
    """A batch directory's cells from before a default changed are not reused after it."""
    from av_clpf.core.config import LearnerConfig, TrainConfig

    key = parse_sweep(BASE, "a.toml").cells()[0]
    assert key.to_dict()["defaults"] == cells_mod.defaults_digest()
    changed = cells_mod.defaults_digest(TrainConfig(learner=LearnerConfig(fit_tolerance=0.0)))
    assert changed != cells_mod.defaults_digest()
    assert cell_id({**key.to_dict(), "defaults": changed}) != key.id


def test_a_changed_av_model_default_gives_new_av_cell_ids():
    """The AV model's and the worlds' configs are in AV keys only: box-pushing keys stay as they were."""
    from av_clpf.road.discretize import AVConfig

    av = {
        **BASE,
        "scenarios": [{"domain": "av", "train": "train", "tests": ["test1"], "agents": ["reactive"]}],
    }
    key = parse_sweep(av, "a.toml").cells()[0].to_dict()
    assert key["model_defaults"] == cells_mod.model_defaults_digest()
    changed = cells_mod.model_defaults_digest(av=AVConfig(line_dwell=False, line_roll=False))
    assert changed != key["model_defaults"]
    assert cell_id({**key, "model_defaults": changed}) != cell_id(key)
    assert cells_mod.model_defaults_digest(("highway-env",)) != cells_mod.model_defaults_digest(("sumo",))
    assert "model_defaults" not in parse_sweep(BASE, "a.toml").cells()[0].to_dict()


def test_a_re_made_calibration_gives_new_av_cell_ids(tmp_path):
    """The calibration files an AV cell's envs load are in its key, by their bytes: a cell
    computed before a calibration was re-made is computed anew, not reused."""
    from av_clpf.road.domain import calibration_file
    from av_clpf.scenarios import scenarios_root

    bundled = calibration_file("train")
    assert bundled is not None and bundled.parent.name == "calibration"
    mine = tmp_path / "mine.json"
    mine.write_bytes(bundled.read_bytes())
    net = scenarios_root() / "av" / "train.net.xml.gz"
    scenario = tmp_path / "mine.toml"
    scenario.write_text(f'network = "{net}"\ncalibration = "mine.json"\n')
    assert calibration_file(scenario) == mine.resolve()

    def key(train):
        cells_mod._calibrations.cache_clear()
        sweep = {
            **BASE,
            "scenarios": [{"domain": "av", "train": train, "tests": ["test1"], "agents": ["reactive"]}],
        }
        return parse_sweep(sweep, "a.toml").cells()[0].to_dict()

    same = key(str(scenario))
    assert same["calibrations"] == key("train")["calibrations"]  # the same bytes as the bundled file
    mine.write_bytes(bundled.read_bytes() + b"\n")  # re-made: other bytes
    assert cell_id(key(str(scenario))) != cell_id(same)
    assert "calibrations" not in parse_sweep(BASE, "a.toml").cells()[0].to_dict()


def test_cell_id_pinned():
    key = {
        "domain": "box-pushing",
        "train": "train",
        "tests": ["test1"],
        "env_keys": ["train", "test1"],
        "agent": "U(1,4)",
        "human": {"eps": 0.1, "horizon": "H=3", "beta": [1.0]},
        "seed": 0,
        "exploration": True,
        "epochs": 10,
        "episodes": 10000,
    }
    # Pinned: a change of the id scheme would silently orphan every finished cell on disk.
    assert cell_id(key) == "box-pushing_U_1_4_h3_s0_06520484b2"


def test_atomic_cell_write(tmp_path, monkeypatch):
    key = parse_sweep(BASE, "a.toml").cells()[0].to_dict()
    outcome = {"cell": cells_mod.failed_cell(key, ValueError("x")), "run": {}}

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        cells_mod.write_cell(tmp_path, outcome)
    monkeypatch.undo()
    assert list((tmp_path / "cells").iterdir()) == []  # neither a cell nor a temporary file
    # A stray temporary (a SIGKILL mid-write) is never read as a cell.
    (tmp_path / "cells" / f".{cell_id(key)}.json.abc.tmp").write_text('{"format": 1, "trunc')
    assert load_cells(tmp_path) == []
    path = cells_mod.write_cell(tmp_path, outcome)
    assert [c["id"] for c in load_cells(tmp_path)] == [path.stem]
    assert cells_mod.clean_temporaries(tmp_path) == 1


# --- running ----------------------------------------------------------------------------------


def test_resume_recomputes_only_missing_cells(reference, tiny, tmp_path, monkeypatch):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    assert (out / "sweep.toml").read_text() == TINY
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["format"] == 1 and meta["fingerprint"] == load_sweep(tiny).fingerprint
    assert meta["cells"] == [k.id for k in load_sweep(tiny).cells()]
    assert Sweep.from_dict(meta["sweep"]).fingerprint == meta["fingerprint"]
    for cell in load_cells(out):
        assert cell["status"] == "ok" and cell["error"] is None
        assert set(cell["result"]["envs"]) == {"train", "test1"}
        assert (out / "runs" / cell["id"] / "metrics.json").is_file()
    victim = sorted(mtimes(out))[3]
    (out / "cells" / victim).unlink()
    (out / "cells" / ".stray.json.x.tmp").write_text("{")
    before = mtimes(out)
    calls = []
    real = runner_mod.compute_cell
    monkeypatch.setattr(runner_mod, "compute_cell", lambda k: calls.append(k) or real(k))
    r = run_batch(load_sweep(tiny), out, workers=1)
    assert (r.total, r.done, r.skipped, r.failed) == (N_TINY, 1, N_TINY - 1, 0)
    assert [cell_id(k) for k in calls] == [victim[: -len(".json")]]
    after = mtimes(out)
    assert {k: after[k] for k in before} == before  # finished cells untouched
    assert numbers(out) == numbers(reference)
    assert not list((out / "cells").glob(".*.tmp"))
    r = run_batch(load_sweep(tiny), out, workers=1)
    assert (r.done, r.skipped) == (0, N_TINY) and len(calls) == 1


def test_changed_sweep_is_refused(reference, tiny, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    changed = dataclasses.replace(load_sweep(tiny), episodes=101)
    with pytest.raises(InputError, match="holds cells of a different sweep .*use a new --out"):
        run_batch(changed, out, workers=1)
    assert numbers(out) == numbers(reference)


def test_more_or_fewer_seeds_reuse_the_finished_cells(reference, tiny, tmp_path, monkeypatch):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    sweep = load_sweep(tiny)
    calls = []
    real = runner_mod.compute_cell
    monkeypatch.setattr(runner_mod, "compute_cell", lambda k: calls.append(k) or real(k))
    fewer = dataclasses.replace(sweep, seeds=sweep.seeds[:1])
    assert fewer.family == sweep.family and fewer.fingerprint != sweep.fingerprint
    r = run_batch(fewer, out, workers=1)
    assert (r.done, r.skipped) == (0, len(fewer.cells())) and calls == []
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["cells"] == [k.id for k in fewer.cells()] and meta["fingerprint"] == fewer.fingerprint
    more = dataclasses.replace(sweep, seeds=(*sweep.seeds, max(sweep.seeds) + 1))
    r = run_batch(more, out, workers=1)
    per_seed = len(sweep.cells()) // len(sweep.seeds)
    assert (r.done, r.skipped) == (per_seed, N_TINY) and len(calls) == per_seed
    assert {k["seed"] for k in calls} == {max(sweep.seeds) + 1}


def test_failing_cell_is_recorded_and_retried(tmp_path, monkeypatch, capsys):
    path = tmp_path / "s.toml"
    path.write_text(TINY.replace("seeds = [0, 1, 2]", "seeds = [0]").replace('"U(1,4)"', '"oracle"'))
    real = experiment.run_job

    def flaky(job):
        if job.spec.agent == "reactive":
            raise ValueError("boom\nsecond line")
        return real(job)

    monkeypatch.setattr(experiment, "run_job", flaky)
    out = tmp_path / "out"
    assert cli.main(["batch", str(path), "--out", str(out), "--workers", "1"]) == 1
    printed = capsys.readouterr()
    cells = {c["key"]["agent"]: c for c in load_cells(out)}
    assert cells["reactive"]["status"] == "failed" and cells["reactive"]["result"] is None
    assert cells["reactive"]["error"] == "ValueError: boom second line"
    assert "Traceback" in cells["reactive"]["traceback"]
    assert cells["ignorant"]["status"] == cells["oracle"]["status"] == "ok"
    assert f"failed: {cells['reactive']['id']}" in printed.out
    monkeypatch.setattr(experiment, "run_job", real)
    assert cli.main(["batch", str(path), "--out", str(out), "--workers", "1"]) == 0
    assert "1 failed before, retrying" in capsys.readouterr().err
    assert {c["status"] for c in load_cells(out)} == {"ok"}


CLI_NO_RAY = (
    "import sys\n"
    "from av_clpf.cli import main\n"
    "rc = main(sys.argv[1:])\n"
    "assert 'ray' not in sys.modules, 'the local executor imported ray'\n"
    "sys.exit(rc)\n"
)


def _wait_for_cells(p: subprocess.Popen, out: Path, n: int, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while len(list((out / "cells").glob("*.json"))) < n:
        assert p.poll() is None, p.communicate()
        assert time.monotonic() < deadline, "no cell appeared in time"
        time.sleep(0.05)


def _default_sigint() -> None:
    """Run the child with SIGINT's default action: a shell's background job (as CI may start the
    tests) inherits SIGINT ignored, and Python then never raises KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_interrupt_and_kill_then_resume(reference, tiny, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "av_clpf", "batch", str(tiny), "--out", str(out), "--workers", "2"]
    # Ctrl-C after the first cell: exit 130, only complete cells on disk.
    p = subprocess.Popen(
        cmd, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint
    )
    _wait_for_cells(p, out, 1)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130 and "interrupted" in err
    assert not (out / LOCK_FILE).exists()  # Ctrl-C removes the lock file too
    first = mtimes(out)
    assert 1 <= len(first) < N_TINY
    # SIGKILL after one more cell: no chance to clean up.
    p = subprocess.Popen(
        cmd, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_default_sigint
    )
    _wait_for_cells(p, out, len(first) + 1)
    p.kill()
    p.communicate(timeout=60)
    second = mtimes(out)
    assert len(second) < N_TINY, "the batch finished before it could be killed"
    assert (out / LOCK_FILE).exists()  # SIGKILL leaves the file behind (not the lock: see below)
    for name in second:
        json.loads((out / "cells" / name).read_text())  # every cell file is complete
    # The rerun (inline, to save the workers' start-up) completes the sweep, recomputes nothing
    # finished, and never imports ray.
    rerun = [sys.executable, "-c", CLI_NO_RAY, "batch", str(tiny), "--out", str(out), "--workers", "1"]
    p = subprocess.run(rerun, env=env(), capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr  # the killed holder's lock file was recognised as stale
    assert f"{len(second)} skipped" in p.stdout
    assert not (out / LOCK_FILE).exists()
    after = mtimes(out)
    assert len(after) == N_TINY and {k: after[k] for k in second} == second
    assert numbers(out) == numbers(reference)  # the same numbers as uninterrupted


def test_ray_executor_matches_local(reference, tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("PYTHONPATH", env()["PYTHONPATH"])  # Ray's workers find this checkout
    out = tmp_path / "ray"
    # The tiny sweep's first seed: its 3 cells (a baseline and two learners) on 2 Ray workers,
    # the same cell ids as the reference's (a seed subset reuses cells: see the test above).
    sweep = dataclasses.replace(load_sweep(tiny), seeds=load_sweep(tiny).seeds[:1])
    n = len(sweep.cells())
    assert n == N_TINY // 3
    r = run_batch(sweep, out, executor="ray", workers=2)
    assert (r.total, r.done, r.failed) == (n, n, 0)
    ours, local = numbers(out), numbers(reference)
    assert len(ours) == n and ours == {k: local[k] for k in ours}
    import ray

    assert not ray.is_initialized()  # the instance it started is shut down


def test_executor_settings_are_checked(tiny, tmp_path):
    with pytest.raises(InputError, match="--address needs --executor ray"):
        run_batch(load_sweep(tiny), tmp_path / "a", address="auto")
    with pytest.raises(InputError, match="--workers must be >= 1"):
        run_batch(load_sweep(tiny), tmp_path / "b", workers=0)
    with pytest.raises(InputError, match="unknown executor 'dask'"):
        run_batch(load_sweep(tiny), tmp_path / "c", executor="dask")
    assert not any(tmp_path.iterdir())  # checked before anything is written


HOLDER = (
    "import sys, time\n"
    "from av_clpf.files import hold_directory\n"
    "with hold_directory(sys.argv[1], 'test holder'):\n"
    "    print('held', flush=True)\n"
    "    time.sleep(600)\n"
)


def test_a_directory_in_use_is_refused_until_its_holder_dies(tiny, tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(out)], env=env(), stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(
            InputError, match=rf"{out} is in use by pid {holder.pid} on .*\(test holder, since"
        ):
            run_batch(load_sweep(tiny), out, workers=1)
        assert not (out / "sweep.json").exists()  # refused before touching anything
        cli = [sys.executable, "-m", "av_clpf", "batch", str(tiny), "--out", str(out), "--workers", "1"]
        p = subprocess.run(cli, env=env(), capture_output=True, text=True, timeout=300)
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
        assert f"is in use by pid {holder.pid}" in p.stderr and "Traceback" not in p.stderr
    finally:
        holder.kill()  # SIGKILL: no chance to release anything by hand
        holder.wait(timeout=60)
    from av_clpf.files import hold_directory

    assert (out / LOCK_FILE).exists()  # the killed holder's file, stale: taken over below
    with hold_directory(out, "after the kill"), hold_directory(out):  # free again; nested holds count
        assert "after the kill" in (out / LOCK_FILE).read_text()
    assert not (out / LOCK_FILE).exists()  # the holder removes it when it lets go


def test_the_lock_file_goes_on_error_and_a_file_opened_before_its_removal_is_not_held(tmp_path):
    from av_clpf.files import hold_directory

    out = tmp_path / "out"
    with pytest.raises(RuntimeError), hold_directory(out, "failing"):
        assert (out / LOCK_FILE).exists()
        raise RuntimeError("boom")
    assert out.is_dir() and not (out / LOCK_FILE).exists()


def test_a_lock_file_removed_while_it_was_being_locked_is_not_held(tmp_path, monkeypatch):
    """Between our open() and flock(), the last holder removes the file and a new process makes a
    new one: the lock taken is on a deleted file, so the check after flock starts over."""
    import fcntl

    from av_clpf.files import hold_directory

    out = tmp_path / "out"
    out.mkdir()
    real, raced = fcntl.flock, []

    def racing_flock(fd: int, op: int) -> None:
        if not raced:
            raced.append(True)
            (out / LOCK_FILE).unlink()
            (out / LOCK_FILE).write_text("")
        real(fd, op)

    monkeypatch.setattr(fcntl, "flock", racing_flock)
    with hold_directory(out, "after the race"):
        monkeypatch.setattr(fcntl, "flock", real)
        assert raced and "after the race" in (out / LOCK_FILE).read_text()
        other = subprocess.run(
            [sys.executable, "-c", HOLDER, str(out)], env=env(), capture_output=True, text=True, timeout=120
        )
        assert other.returncode != 0 and "is in use by pid" in other.stderr


def test_prestarted_workers_are_adopted_by_a_matching_pool_and_stopped_otherwise():
    from av_clpf.experiments import pool

    try:
        pool.prestart(2)
        early = pool._prestarted
        assert early is not None and len(early._pool._processes) == 2  # spawned before any task
        adopted = pool.make_pool(abs, "local", 2, None, 5)
        assert adopted is early and pool._prestarted is None
        got = {d.tag: d.value for d in pool.run_tasks(adopted, [(i, -i) for i in range(5)]) if d}
        assert got == {i: i for i in range(5)}
        adopted.close()
        pool.prestart(2)
        spare = list(pool._prestarted._pool._processes.values())
        assert isinstance(pool.make_pool(abs, "local", 1, None, 5), pool.InlinePool)  # inline
        assert pool._prestarted is None and not any(p.is_alive() for p in spare)
        pool.prestart(2)  # a worker killed before adoption breaks the pool: a new one is made
        broken = pool._prestarted
        next(iter(broken._pool._processes.values())).kill()
        deadline = time.monotonic() + 30
        while not broken._pool._broken and time.monotonic() < deadline:
            time.sleep(0.05)
        fresh = pool.make_pool(abs, "local", 2, None, 2)
        assert fresh is not broken
        assert {d.tag: d.value for d in pool.run_tasks(fresh, [(1, -1), (2, -2)]) if d} == {1: 1, 2: 2}
        fresh.close()
    finally:
        pool.discard_prestarted()


def test_a_failed_numba_warm_up_leaves_the_workers_working(tmp_path, monkeypatch, capfd):
    """The warm-up is a head start only: where its lock directory cannot be had (here a file in
    its place), warm workers say so on stderr and run their tasks."""
    from av_clpf.core import warmup
    from av_clpf.experiments import pool

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    (tmp_path / warmup.lock_path().name).write_text("not a directory")
    workers = pool.make_pool(abs, "local", 2, None, 3, warm=True)
    try:
        got = {d.tag: d.value for d in pool.run_tasks(workers, [(i, -i) for i in range(3)]) if d}
    finally:
        workers.close()
    assert got == {0: 0, 1: 1, 2: 2}
    assert "numba warm-up skipped" in capfd.readouterr().err
