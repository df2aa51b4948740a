"""The AV's actions (paper Section VI-A-2): a direction of travel and a speed modulation.

"Actions a in A are represented by a direction of travel and a speed modulation (acceleration,
soft brake, hard brake, and nothing)". An action index is ``direction * 4 + modulation``; these
helpers are the one place that arithmetic is written.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Direction(IntEnum):
    """Direction of travel at the junction ahead (SUMO ``connection.getDirection()`` classes)."""

    LEFT = 0
    STRAIGHT = 1
    RIGHT = 2
    UTURN = 3


class Modulation(IntEnum):
    """Speed modulation over one decision period."""

    ACCELERATE = 0
    NOTHING = 1
    SOFT_BRAKE = 2
    HARD_BRAKE = 3


DIRECTIONS = tuple(d.name.lower() for d in Direction)
"""Names of the directions, index = :class:`Direction` value."""
MODULATIONS = tuple(m.name.lower() for m in Modulation)
"""Names of the modulations, index = :class:`Modulation` value."""
NUM_DIRECTIONS = len(Direction)
NUM_MODULATIONS = len(Modulation)
NUM_ACTIONS = NUM_DIRECTIONS * NUM_MODULATIONS
ACTION_NAMES = tuple(f"{d}/{m}" for d in DIRECTIONS for m in MODULATIONS)
"""``"direction/modulation"`` of every action index."""
SUMO_DIRECTION = {"l": Direction.LEFT, "L": Direction.LEFT, "s": Direction.STRAIGHT}
SUMO_DIRECTION |= {"r": Direction.RIGHT, "R": Direction.RIGHT, "t": Direction.UTURN}
"""SUMO direction letters to directions ('L', 'R' are partial turns)."""


def action_index(direction, modulation):
    """Action index of a direction and a modulation (numpy arrays broadcast)."""
    return np.asarray(direction) * NUM_MODULATIONS + np.asarray(modulation)


def direction_of(actions):
    """The direction part of action indices (numpy arrays allowed)."""
    return np.asarray(actions) // NUM_MODULATIONS


def modulation_of(actions):
    """The modulation part of action indices (numpy arrays allowed)."""
    return np.asarray(actions) % NUM_MODULATIONS


__all__ = [
    "ACTION_NAMES",
    "DIRECTIONS",
    "MODULATIONS",
    "NUM_ACTIONS",
    "NUM_DIRECTIONS",
    "NUM_MODULATIONS",
    "SUMO_DIRECTION",
    "Direction",
    "Modulation",
    "action_index",
    "direction_of",
    "modulation_of",
]
