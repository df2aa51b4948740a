"""The one rule for an invalid action, and the action-mask API, of every env of this kit.

**The rule.** An action of the action space that the current state's mask rules out (the
MDP's ``action_mask``) is replaced by the state's *default action*: the first valid action of
the env's preference order (:attr:`ValidActions.action_preference`). The step then runs as if
the default had been chosen; its ``info["invalid_action"]`` is True and ``info["action_taken"]``
names the action that ran, and the env's first such step issues one
:class:`InvalidActionWarning`. An action outside the action space raises ``ValueError``.

Why a replacement and not an error: a learner without masks (PPO, DQN, a random policy,
gymnasium's ``check_env``) samples every action, and a raise would stop it; a silent no-op (the
old behaviour) taught it nothing and left the state where it was. The default action is a
legal move of the tabular MDP, so the step stays one the model describes.

**The mask API.** ``env.action_masks()`` (the convention of sb3-contrib's ``MaskablePPO``)
returns the current state's mask, bool [A]; ``info["action_mask"]`` carries the same mask
after every reset and step.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np


class InvalidActionWarning(UserWarning):
    """An env replaced an invalid action by the state's default action (issued once per env)."""


def default_action(mask: np.ndarray, preference: Sequence[int]) -> int:
    """The first action of ``preference`` that ``mask`` allows; -1 if it allows none."""
    for a in preference:
        if mask[a]:
            return int(a)
    return -1


class ValidActions:
    """Mixin of the envs: :meth:`action_masks` and the invalid-action rule (module docstring).

    A subclass sets :attr:`action_preference`, implements :meth:`current_mask` and calls
    :meth:`valid_action` at the start of ``step``.
    """

    action_preference: tuple[int, ...] = ()
    """Every action index once, most preferred first: the default action is the first valid one."""
    _warned_invalid: bool = False

    def current_mask(self) -> np.ndarray:
        """The valid actions of the current state, bool [A]."""
        raise NotImplementedError

    def action_masks(self) -> np.ndarray:
        """The valid actions of the current state, bool [A] (sb3-contrib ``MaskablePPO``)."""
        return np.asarray(self.current_mask(), dtype=bool).copy()

    def valid_action(self, action: object) -> tuple[int, bool]:
        """(the action to run, whether ``action`` was invalid and replaced by the default).

        Raises:
            ValueError: ``action`` is outside the action space.
        """
        space = self.action_space  # type: ignore[attr-defined]
        if not space.contains(action):
            raise ValueError(f"action must lie in {space}, got {action!r}")
        a = int(action)  # type: ignore[call-overload]
        mask = self.current_mask()
        if mask[a]:
            return a, False
        default = default_action(mask, self.action_preference)
        if default < 0:  # an absorbing state has no valid action to replace it with
            return a, False
        if not self._warned_invalid:
            self._warned_invalid = True
            warnings.warn(
                f"{type(self).__name__}: action {a} is invalid in this state; the state's default "
                f"action {default} runs instead (info['invalid_action'] marks every such step; "
                "mask actions with env.action_masks() or info['action_mask'] to avoid it)",
                InvalidActionWarning,
                stacklevel=2,
            )
        return default, True


__all__ = ["InvalidActionWarning", "ValidActions", "default_action"]
