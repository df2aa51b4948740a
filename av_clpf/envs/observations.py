"""The observation options of every env of this kit: the state index, or the paper's state tuple.

``observation=`` (a keyword of ``gymnasium.make``):

- ``"index"`` (default): ``Discrete(S)``, the tabular MDP's state index;
- ``"tuple"``: ``MultiDiscrete(sizes)``, the paper's state tuple as int64 [n], one entry per
  component (an MLP policy one-hot encodes it, e.g. stable-baselines3's ``MlpPolicy``);
- ``"dict"``: ``Dict`` of one ``Discrete`` per component, by name (stable-baselines3's
  ``MultiInputPolicy``, or gymnasium's ``FlattenObservation``).

Each env describes its tuple once, as a :class:`StateTuple`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from gymnasium import spaces

Observation = Literal["index", "tuple", "dict"]
"""The observation options."""
OBSERVATIONS: tuple[str, ...] = get_args(Observation)


@dataclass(frozen=True)
class StateTuple:
    """The components of an env's state tuple: names and numbers of values."""

    names: tuple[str, ...]
    """Component names, in tuple order."""
    sizes: tuple[int, ...]
    """Values per component: component i lies in ``range(sizes[i])``."""

    def space(self, kind: str, num_states: int) -> spaces.Space:
        """The observation space of option ``kind`` (``num_states`` for ``"index"``)."""
        check(kind)
        if kind == "index":
            return spaces.Discrete(num_states)
        if kind == "tuple":
            return spaces.MultiDiscrete(np.array(self.sizes, np.int64), dtype=np.int64)
        return spaces.Dict({n: spaces.Discrete(k) for n, k in zip(self.names, self.sizes, strict=True)})

    def observe(self, kind: str, state: int, values: np.ndarray) -> int | np.ndarray | dict[str, int]:
        """The observation of ``state`` whose tuple is ``values`` (int [n], in :attr:`names` order)."""
        if kind == "index":
            return int(state)
        if kind == "tuple":
            return np.asarray(values, dtype=np.int64)
        return {n: int(v) for n, v in zip(self.names, values, strict=True)}


def check(kind: str) -> str:
    """``kind`` if it is an observation option; ValueError naming the options otherwise."""
    if kind not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {', '.join(OBSERVATIONS)}, got {kind!r}")
    return kind


__all__ = ["OBSERVATIONS", "Observation", "StateTuple", "check"]
