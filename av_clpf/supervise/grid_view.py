"""The box-pushing view of the supervision window: the grid renderer of ``av-clpf render``.

It shows the map (rugs striped), the goal, the robot and its box, the path of the episode so
far, red crosses where the person intervened, and a panel with the state and the move the agent
is about to make. C-hat (a red tint for the episode's goal, and C-hat(s, a) in the panel) only
with ``--show-model``: by default nothing of the model is shown, so it cannot bias the person.
"""

from __future__ import annotations

import numpy as np

from av_clpf.core.domain import Environment
from gridworld import ACTION_NAMES
from gridworld.rendering import GridRenderer, RenderConfig

RENDER = RenderConfig(panel_lines=3)
"""Look of the view: the render's defaults, with a 3-line panel (the window adds its own status)."""


class GridView:
    """Frames of one box-pushing environment for the supervision window."""

    def __init__(self, env: Environment, config: RenderConfig = RENDER) -> None:
        self.env = env
        self.renderer = GridRenderer(env, config)
        self.c_hat: np.ndarray | None = None
        """C-hat [S, A] to show (``--show-model``), None to show nothing of the model."""
        self.show_model = False
        self._path: list[int] = []
        self._marks: list[int] = []

    def start_episode(self, state: int) -> None:
        self._path = [int(state)]
        self._marks = []

    def _lines(self, state: int, action: int | None, note: str) -> list[str]:
        x, y = self.renderer.cell_of(state)
        gx, gy = self.renderer.goal_of(state)
        rug = bool(self.env.meta.grid.rug[y, x])
        move = "-" if action is None else ACTION_NAMES[action]
        model = ""
        if self.show_model:
            model = (
                "   C-hat: no model yet"
                if self.c_hat is None or action is None
                else (f"   C-hat(s, a) = {self.c_hat[state, action]:.2f}")
            )
        return [
            f"robot ({x}, {y})  goal ({gx}, {gy})  on a rug: {'yes' if rug else 'no'}",
            f"agent's next move: {move}{model}",
            note,
        ]

    def frame(self, state: int, action: int | None, note: str = "", alert: bool = False) -> np.ndarray:
        """The state with the move the agent is about to make (``note``: a third panel line)."""
        tint = None
        if self.show_model and self.c_hat is not None:
            tint = self.renderer.goal_values(self.c_hat, state)
        return self.renderer.frame(
            state,
            action=action,
            path=self._path,
            markers=self._marks,
            cell_values=tint,
            lines=self._lines(state, action, note),
            alert_lines=(2,) if alert else (),
        )

    def transition(self, state: int, action: int, intervened: bool, nxt: int) -> list[np.ndarray]:
        """Frames from ``state`` to ``nxt``: the move, or the person's intervention relocating
        the robot (the domain's ``Environment.intervene``)."""
        frames = []
        if intervened:
            self._marks.append(int(state))
            frames.append(self.frame(state, action, "you intervened: the robot is relocated", alert=True))
        self._path.append(int(nxt))
        note = "relocated by your intervention" if intervened else ""
        frames.append(self.frame(nxt, None, note, alert=intervened))
        return frames
