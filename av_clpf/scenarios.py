"""Resolve scenario names to files: the one function every command goes through.

A scenario is a bundled name (``train``, ``test1`` ... within a domain) or a path to a file of
that domain. Files are recognised by their content, whatever their name (:func:`sniff`): an
ASCII box-pushing map (two integer header lines, the format of the negative-side-effects
literature, usually ``.map`` but often ``.txt`` or nothing), a SUMO network (XML, gzipped or
not) or an AV scenario TOML (a ``network`` key). Bundled files live in the checkout's top-level
``scenarios/{box-pushing,av,sweeps}/`` (one copy); a wheel carries that folder inside the package
as ``av_clpf/data/scenarios/`` (the build's force-include). :func:`scenarios_root` finds it
either way, never through the working directory; ``AV_CLPF_SCENARIOS`` overrides it.
"""

from __future__ import annotations

import os
import tomllib
from importlib.resources import files
from pathlib import Path

from av_clpf.errors import InputError

DOMAINS = ("box-pushing", "av")
"""The domains, which are also the folders of the bundled scenarios."""
SWEEPS = "sweeps"
"""The folder of the bundled sweep files (``av-clpf batch NAME``)."""
_SUFFIXES = {"box-pushing": (".map",), "av": (".toml", ".net.xml", ".net.xml.gz"), SWEEPS: (".toml",)}
"""File suffixes of bundled files; the first one names the bundled scenarios of a folder."""
_KIND = {"box-pushing": "a box-pushing map", "av": "a SUMO network or AV scenario"}
SNIFF_BYTES = 4096
"""How much of a file :func:`sniff` reads to tell a map from a network [bytes]."""
TOML_LIMIT = 1 << 20
"""Larger files are not parsed as TOML when sniffing (no scenario TOML is that large) [bytes]."""


PACKAGED = ("data", "scenarios")
"""Where a wheel puts the top-level ``scenarios/`` folder inside the ``av_clpf`` package."""


def scenarios_root() -> Path:
    """The folder holding the bundled scenarios: ``AV_CLPF_SCENARIOS`` if set, else the copy
    inside an installed wheel (``av_clpf/data/scenarios``), else the checkout's ``scenarios/``
    (an editable install or a source tree)."""
    env = os.environ.get("AV_CLPF_SCENARIOS")
    if env:
        return Path(env)
    packaged = files("av_clpf").joinpath(*PACKAGED)
    if not isinstance(packaged, Path):  # a zipped install: SUMO and sumolib need real files
        raise InputError(f"{packaged}: the bundled scenarios are not plain files; set AV_CLPF_SCENARIOS")
    if packaged.is_dir():
        return packaged
    checkout = Path(__file__).resolve().parent.parent / "scenarios"
    if checkout.is_dir():
        return checkout
    raise InputError(f"no bundled scenarios at {packaged} or {checkout}; set AV_CLPF_SCENARIOS")


def check_domain(domain: str) -> str:
    """``domain`` if it is one of :data:`DOMAINS`, else InputError."""
    if domain not in DOMAINS:
        raise InputError(f"unknown domain {domain!r}; expected one of {', '.join(DOMAINS)}")
    return domain


def bundled(domain: str) -> list[str]:
    """Names of the bundled scenarios of a domain (or of the bundled sweeps, ``sweeps``)."""
    if domain != SWEEPS:
        check_domain(domain)
    suffix = _SUFFIXES[domain][0]
    return sorted(p.name[: -len(suffix)] for p in (scenarios_root() / domain).glob(f"*{suffix}"))


def looks_like_path(text: str, base: Path | None = None) -> bool:
    """Whether a scenario argument names a file rather than a bundled scenario.

    It does when it has a suffix or a path separator, or when it is a file (relative to ``base``,
    default the working directory), so that a map without an extension is found too. A folder
    of that name (``av-clpf batch smoke --out smoke``) does not hide the bundled one.
    """
    return bool(Path(text).suffix) or "/" in text or os.sep in text or ((base or Path()) / text).is_file()


def sniff(path: Path) -> str | None:
    """The domain whose scenario format a file's content is in, or None if it is neither."""
    kind = content_kind(path)
    return None if kind is None else "box-pushing" if kind == "map" else "av"


def content_kind(path: Path) -> str | None:
    """What a file's content is, whatever its name: ``network`` (a SUMO network, XML or gzip),
    ``map`` (a box-pushing ASCII map), ``toml`` (an AV scenario TOML), or None."""
    try:
        with open(path, "rb") as f:
            head = f.read(SNIFF_BYTES)
        size = os.path.getsize(path)
    except OSError:
        return None
    if head[:2] == b"\x1f\x8b":  # gzip: a compressed SUMO network
        return "network"
    text = head.decode("utf-8-sig", errors="replace")
    if text.lstrip().startswith("<"):  # XML: a SUMO network
        return "network"
    lines = text.splitlines()
    if len(lines) >= 2 and all(line.strip().isdigit() for line in lines[:2]):
        return "map"  # height and width header lines of an ASCII map
    if size > TOML_LIMIT:
        return None
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, OSError):
        return None
    return "toml" if "network" in data else None


def _by_suffix(text: str) -> str | None:
    for domain in DOMAINS:
        if text.endswith(_SUFFIXES[domain]):
            return domain
    return None


def resolve(domain: str, name_or_path: str | os.PathLike[str]) -> Path:
    """The file behind a scenario name or path; raise InputError if there is none.

    A file whose content is unrecognised goes to the domain's own parser (so a malformed map
    gets its ``file:line:column`` error); a file of the other domain is refused in one line.
    """
    check_domain(domain)
    text = os.fspath(name_or_path)
    if looks_like_path(text):
        path = Path(text)
        if not path.is_file():
            raise InputError(f"{text}: no such scenario file")
        found = sniff(path) or _by_suffix(text)
        if found is not None and found != domain:
            raise InputError(f"{text}: its content is {_KIND[found]}, not a scenario of the {domain} domain")
        return path
    folder = scenarios_root() / domain
    for suffix in _SUFFIXES[domain]:
        candidate = folder / f"{text}{suffix}"
        if candidate.is_file():
            return candidate
    known = ", ".join(bundled(domain)) or "none"
    raise InputError(f"unknown {domain} scenario {text!r} (bundled: {known}; or give a file path)")


def resolve_sweep(name_or_path: str | os.PathLike[str]) -> Path:
    """A sweep file: a bundled sweep name (``smoke``, ``paper``, ``beyond``) or a path."""
    text = os.fspath(name_or_path)
    if looks_like_path(text):
        return Path(text)
    path = scenarios_root() / SWEEPS / f"{text}.toml"
    if not path.is_file():
        known = ", ".join(bundled(SWEEPS)) or "none"
        raise InputError(f"unknown sweep {text!r} (bundled: {known}; or give a .toml path)")
    return path


def scenario_name(path: Path) -> str:
    """The env key used in results: the file name without its scenario suffixes."""
    name = path.name
    for suffix in (".net.xml.gz", ".net.xml", ".toml", ".map"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem
