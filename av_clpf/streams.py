"""Every random stream of the kit, in one registry.

A result's randomness comes from named streams, never from a literal: stream ``TAG`` of a run
with seed ``seed`` is ``numpy.random.default_rng([seed, TAG, *keys])`` (:func:`stream`), and a
seed handed to a tool outside numpy (SUMO, randomTrips) is :func:`derived_seed` of the same
list. The tags are unique (:class:`enum.unique`), so two streams cannot collide; the tests check
that no module builds a seeded generator from a literal list instead. Keys below a tag (an
episode, a block, an env's name) make per-item streams, so work can be split over processes
without changing a number. A tag is always used with the same number of keys: numpy pads short
entropy with zeros, so ``[seed, TAG, k]`` and ``[seed, TAG, k, 0]`` would be one stream.
"""

from __future__ import annotations

from enum import IntEnum, unique

import numpy as np


@unique
class Stream(IntEnum):
    """Tags of the streams drawn from a run's seed."""

    EVALUATION = 1
    """Deployment episodes of one env (key: the crc32 of its name,
    :func:`~av_clpf.experiments.deploying.env_rng`)."""
    COLLECTION = 2
    """Supervised episodes of one epoch and the human's choices (keys: the epoch ...), eq. 4."""
    LEARNING = 3
    """Model fitting: minibatches and initialisation, Algorithm 1."""
    SUMO_TRIPS = 5
    """The ego trips of a SUMO evaluation: episode i's trip is its i-th draw."""
    SUMO_SIMULATION = 11
    """The seed of one SUMO simulation of an evaluation (key: its block)."""
    HIGHWAY_EPISODE = 17
    """One highway-env episode: its trip, its traffic and the human (key: the episode)."""
    CALIBRATION_EPISODE = 23
    """One exploring episode of a calibration: its policy, trip and traffic (keys: block, episode)."""
    CALIBRATION_SIMULATION = 29
    """The seed of one SUMO simulation of a calibration (key: its block)."""


@unique
class SimulationStream(IntEnum):
    """Tags below one SUMO simulation's own seed (a :attr:`Stream.SUMO_SIMULATION` or
    :attr:`Stream.CALIBRATION_SIMULATION` derivation)."""

    SUMO = 3
    """SUMO's own ``--seed`` (departures, driver imperfection)."""
    TRAFFIC_CHUNK = 7
    """randomTrips' ``--seed`` of one chunk of background traffic (key: the chunk)."""


def stream(seed: int, tag: int, *keys: int) -> np.random.Generator:
    """The generator of stream ``tag`` (keys below it) of ``seed``."""
    return np.random.default_rng([int(seed), int(tag), *map(int, keys)])


def derived_seed(seed: int, tag: int, *keys: int) -> int:
    """A 31-bit seed for a tool outside numpy (SUMO, randomTrips), from the same list."""
    return int(
        np.random.SeedSequence([int(seed), int(tag), *map(int, keys)]).generate_state(1)[0] % (2**31 - 1)
    )


__all__ = ["SimulationStream", "Stream", "derived_seed", "stream"]
