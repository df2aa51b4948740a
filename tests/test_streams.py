"""The random streams: one registry of unique tags, and no seeded generator built from a literal."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from av_clpf.streams import SimulationStream, Stream, derived_seed, stream

ROOT = Path(__file__).resolve().parents[1]


def test_tags_are_unique_and_streams_are_default_rng_of_the_list():
    assert len({int(t) for t in Stream}) == len(Stream)
    assert len({int(t) for t in SimulationStream}) == len(SimulationStream)
    a = stream(7, Stream.LEARNING).random(3)
    assert np.array_equal(a, np.random.default_rng([7, 3]).random(3))
    assert not np.array_equal(a, stream(7, Stream.COLLECTION).random(3))
    assert stream(7, Stream.HIGHWAY_EPISODE, 4).random() != stream(7, Stream.HIGHWAY_EPISODE, 5).random()
    assert 0 <= derived_seed(7, Stream.SUMO_SIMULATION, 0) < 2**31 - 1


def test_no_module_seeds_a_generator_from_a_literal_list():
    literal = re.compile(r"default_rng\(\s*\[|SeedSequence\(\s*\[")
    found = [
        f"{p.relative_to(ROOT)}:{i}"
        for pkg in ("av_clpf", "gridworld")
        for p in (ROOT / pkg).rglob("*.py")
        if p.name != "streams.py"
        for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
        if literal.search(line) and not line.lstrip().startswith(("#", '"', "``"))
    ]
    assert not found, f"seeded from a literal list, not av_clpf.streams: {found}"
