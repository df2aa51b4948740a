"""Scenario files: bundled package data, recognised by content whatever their name, one-line errors."""

from __future__ import annotations

import gzip
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from av_clpf.errors import InputError
from av_clpf.scenarios import bundled, looks_like_path, resolve, resolve_sweep, scenarios_root, sniff


def av_clpf(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "av_clpf", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


def test_bundled_scenarios_are_the_checkouts_top_level_folder():
    root = scenarios_root()
    # an editable install (the test setup) reads the one copy, the checkout's scenarios/; a wheel
    # carries it as av_clpf/data/scenarios (.ci/run checks the wheel and runs from elsewhere)
    assert root == Path(__file__).resolve().parent.parent / "scenarios"
    assert bundled("box-pushing") == ["test1", "test2", "test3", "train", "unavoidable"]
    assert bundled("av") == [
        "bottleneck",
        "crossing",
        "test1",
        "test2",
        "test3",
        "train",
        "transfer-lights",
        "transfer-rbl",
        "transfer-test",
        "transfer-train",
    ]
    assert {"smoke", "paper", "beyond", "budget"} <= set(bundled("sweeps"))
    assert resolve_sweep("smoke") == root / "sweeps" / "smoke.toml"
    with pytest.raises(InputError, match="unknown sweep 'nope'"):
        resolve_sweep("nope")


def test_env_variable_overrides_the_bundled_folder(tmp_path, monkeypatch):
    (tmp_path / "box-pushing").mkdir()
    shutil.copy(resolve("box-pushing", "test2"), tmp_path / "box-pushing" / "only.map")
    monkeypatch.setenv("AV_CLPF_SCENARIOS", str(tmp_path))
    assert bundled("box-pushing") == ["only"]
    assert resolve("box-pushing", "only") == tmp_path / "box-pushing" / "only.map"
    with pytest.raises(InputError, match="bundled: only"):
        resolve("box-pushing", "train")


def test_sniff_tells_maps_from_networks(tmp_path):
    for name in ("train", "test1"):
        assert sniff(resolve("box-pushing", name)) == "box-pushing"
        assert sniff(resolve("av", name)) == "av"  # the scenario TOML
        assert sniff(resolve("av", name).with_suffix("").with_suffix(".net.xml.gz")) == "av"
    crlf = tmp_path / "crlf"
    crlf.write_bytes(b"\xef\xbb\xbf3\r\n4\r\nxxxx\r\nxS@G\r\nxxxx\r\n")  # BOM and CRLF
    assert sniff(crlf) == "box-pushing"
    net = tmp_path / "plain"
    net.write_bytes(gzip.decompress(resolve("av", "train").with_name("train.net.xml.gz").read_bytes()))
    assert sniff(net) == "av"
    other = tmp_path / "notes.txt"
    other.write_text("hello\nworld\n")
    assert sniff(other) is None


def test_a_scenario_toml_loads_under_any_name(tmp_path):
    """A scenario TOML named .txt or without an extension is read as the TOML it is."""
    from av_clpf.road import load_environment

    toml = resolve("av", "test1")
    shutil.copy(toml.with_name("test1.net.xml.gz"), tmp_path / "test1.net.xml.gz")
    want = load_environment(toml)
    for name in ("scenario.txt", "scenario"):
        copy = tmp_path / name
        copy.write_text(toml.read_text())
        assert sniff(copy) == "av"
        env = load_environment(copy)
        assert env.meta.network_file == (tmp_path / "test1.net.xml.gz").resolve()
        assert env.mdp.num_states == want.mdp.num_states
        assert env.meta.road.dynamics.source == want.meta.road.dynamics.source


def test_path_or_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert not looks_like_path("train")
    assert looks_like_path("train.map") and looks_like_path("maps/train")
    (tmp_path / "mine").write_text("3\n3\nxxx\nx.x\nxxx\n")
    assert looks_like_path("mine") and not looks_like_path("mine", base=tmp_path / "elsewhere")
    (tmp_path / "smoke").mkdir()  # e.g. the output folder of `av-clpf batch smoke --out smoke`
    assert not looks_like_path("smoke") and resolve_sweep("smoke").parent.name == "sweeps"


def test_wrong_domain_is_one_line(tmp_path, cli_inline):
    shutil.copy(resolve("box-pushing", "test1"), tmp_path / "grid.txt")
    with pytest.raises(
        InputError, match=r"grid.txt: its content is a box-pushing map, not a scenario of the av"
    ):
        resolve("av", str(tmp_path / "grid.txt"))
    net = resolve("av", "test1").with_name("test1.net.xml.gz")
    with pytest.raises(
        InputError, match="its content is a SUMO network or AV scenario, not a scenario of the box"
    ):
        resolve("box-pushing", str(net))
    p = cli_inline(
        "train",
        "--domain",
        "av",
        "--agent",
        "ignorant",
        "--scenario",
        str(tmp_path / "grid.txt"),
        "--out",
        str(tmp_path / "r"),
    )
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "box-pushing map" in p.stderr


def test_a_map_trains_and_evaluates_under_any_name(tmp_path, cli_inline):
    """The same map as .map, .txt and without an extension: the same training and scores.

    ``mine.map`` as a user runs it (``python -m av_clpf`` in a subprocess); the other names
    through the same ``main()`` in this process, which saves four interpreter start-ups and also
    checks that a run does not depend on the process it is in."""
    source = resolve("box-pushing", "test2")
    (tmp_path / "maps").mkdir()
    names = ("mine.map", "mine.txt", "mine")
    for name in names:
        shutil.copy(source, tmp_path / "maps" / name)
    results = {}
    for name in names:
        run = tmp_path / f"run-{name}"
        train = ["train", "--agent", "U(1,4)", "--scenario", name, "--epochs", "1", "--out", str(run)]
        cli = av_clpf if name == "mine.map" else cli_inline
        p = cli(*train, cwd=tmp_path / "maps")  # a bare file name, relative to the cwd
        assert p.returncode == 0, p.stderr
        assert json.loads((run / "config.json").read_text())["scenario"] == str(
            (tmp_path / "maps" / name).resolve()
        )
        out = tmp_path / f"eval-{name}.json"
        p = cli("evaluate", str(run), "--episodes", "300", "--json", str(out), cwd=tmp_path)  # elsewhere
        assert p.returncode == 0, p.stderr
        result = json.loads(out.read_text())
        assert result["env"] == "mine" and result["episodes"] == 300
        epochs = json.loads((run / "metrics.json").read_text())["epochs"]
        metrics = [{k: v for k, v in e.items() if k != "seconds"} for e in epochs]  # wall time differs
        results[name] = (metrics, {k: v for k, v in result.items() if k != "env"})
    assert results["mine.txt"] == results["mine.map"] == results["mine"]
