"""Resolve scenario names to files: the one function every command goes through.

A scenario is a bundled name (``train``, ``test1`` ... within a domain) or a path to
a file of that domain (an ASCII ``.map`` for box-pushing; ``.net.xml``/``.net.xml.gz``
or a scenario ``.toml`` for the AV domain). Bundled files are package data,
``av_clpf/data/scenarios/{box-pushing,av,sweeps}/``, found through :mod:`importlib.resources`
(never the working directory, so a wheel install has them too); ``AV_CLPF_SCENARIOS``
overrides that folder.
"""

from __future__ import annotations

import os
from importlib.resources import files
from pathlib import Path

from av_clpf.errors import InputError

DOMAINS = ("box-pushing", "av")
_SUFFIXES = {"box-pushing": (".map",), "av": (".toml", ".net.xml", ".net.xml.gz")}


def scenarios_root() -> Path:
    """The folder holding the bundled scenarios."""
    env = os.environ.get("AV_CLPF_SCENARIOS")
    if env:
        return Path(env)
    root = files("av_clpf") / "data" / "scenarios"
    if not isinstance(root, Path):  # a zipped install: SUMO and sumolib need real files
        raise InputError(f"{root}: the bundled scenarios are not plain files; set AV_CLPF_SCENARIOS")
    return root


def check_domain(domain: str) -> str:
    if domain not in DOMAINS:
        raise InputError(f"unknown domain {domain!r}; expected one of {', '.join(DOMAINS)}")
    return domain


def bundled(domain: str) -> list[str]:
    """Names of the bundled scenarios of a domain."""
    folder = scenarios_root() / check_domain(domain)
    names = set()
    for suffix in _SUFFIXES[domain][:1]:
        names.update(p.name[: -len(suffix)] for p in folder.glob(f"*{suffix}"))
    return sorted(names)


def resolve(domain: str, name_or_path: str | os.PathLike[str]) -> Path:
    """The file behind a scenario name or path; raise InputError if there is none."""
    check_domain(domain)
    text = os.fspath(name_or_path)
    path = Path(text)
    if path.suffix or os.sep in text or path.exists():
        if not path.is_file():
            raise InputError(f"{text}: no such scenario file")
        if not text.endswith(_SUFFIXES[domain]):
            raise InputError(
                f"{text}: not a {domain} scenario (expected a {' or '.join(_SUFFIXES[domain])} file)"
            )
        return path
    folder = scenarios_root() / domain
    for suffix in _SUFFIXES[domain]:
        candidate = folder / f"{text}{suffix}"
        if candidate.is_file():
            return candidate
    known = ", ".join(bundled(domain)) or "none"
    raise InputError(f"unknown {domain} scenario {text!r} (bundled: {known}; or give a file path)")


def scenario_name(path: Path) -> str:
    """The env key used in results: the file stem without its suffixes."""
    name = path.name
    for suffix in (".net.xml.gz", ".net.xml", ".toml", ".map"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem
