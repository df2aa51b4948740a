"""Video frames of box-pushing episodes: grid, walls, rugs, goal, robot and box, path, markers.

Model and view apart: :class:`GridRenderer` reads the geometry a box-pushing
:class:`~av_clpf.core.domain.Environment` already carries in ``env.meta`` and returns
H x W x 3 uint8 frames; writing a video is a separate step (:mod:`av_clpf.video`).

The static layer (floor, walls, rugs, grid lines, and an optional per-cell tint such as the
learned constraint probability) is drawn once with numpy and cached; each frame copies it and
draws the goal, path, markers, robot and the text panel with pygame (no display needed).
Frames depend only on their arguments, so the same inputs give bit-identical frames.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from av_clpf.core.domain import Environment
from gridworld.box_pushing import MOVES

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402  (after the prompt switch)

Colour = tuple[int, int, int]
FRAME_MULTIPLE = 16
"""Frame sides are rounded up to a multiple of this [px], the H.264 macro-block size."""


@dataclass(frozen=True)
class RenderConfig:
    """Look of box-pushing frames."""

    cell_px: int = 48
    """Side of one grid cell [px]."""
    font_size: int = 24
    """Size of pygame's default font for the overlay [pt] (24 pt is about 17 px tall)."""
    line_px: int = 21
    """Line pitch of the text panel [px]."""
    panel_lines: int = 5
    """Text lines the panel below the grid holds."""
    padding_px: int = 6
    """Inner margin of the text panel [px]."""
    grid_line_px: int = 1
    """Width of the lines between cells [px]."""
    path_px: int = 3
    """Width of the path polyline [px]."""
    robot_radius: float = 0.3
    """Robot disc radius [cells]."""
    box_side: float = 0.32
    """Side of the pushed box, drawn ahead of the robot [cells]."""
    marker_size: float = 0.28
    """Half-size of an intervention marker (a cross) [cells]."""
    tint_alpha: float = 0.6
    """Opacity of a per-cell tint at value 1 (the tint scales linearly with the value) [0, 1]."""
    tint_inset: float = 0.18
    """Inset of the tint square from the cell border [cells]."""
    rug_stripe_px: int = 6
    """Period of the rug's diagonal stripes [px]."""
    floor: Colour = (236, 234, 224)
    """Free cells [RGB]."""
    wall: Colour = (58, 58, 58)
    """Walls, and the margin when the width is rounded up [RGB]."""
    rug: Colour = (199, 146, 84)
    """Rug cells (phi = 1) [RGB]."""
    rug_stripe: Colour = (176, 118, 60)
    """The rug's diagonal stripes [RGB]."""
    grid_line: Colour = (205, 202, 190)
    """Lines between free cells [RGB]."""
    goal: Colour = (62, 168, 84)
    """The goal cell [RGB]."""
    path: Colour = (52, 104, 214)
    """The robot's path so far [RGB]."""
    robot: Colour = (28, 48, 120)
    """The robot disc [RGB]."""
    box: Colour = (140, 92, 44)
    """The pushed box [RGB]."""
    marker: Colour = (214, 38, 38)
    """Intervention (or violation) crosses [RGB]."""
    tint: Colour = (214, 38, 38)
    """Per-cell value tint, e.g. C-hat [RGB]."""
    panel: Colour = (250, 250, 246)
    """Text panel background [RGB]."""
    text: Colour = (30, 30, 30)
    """Panel text [RGB]."""
    alert_text: Colour = (196, 24, 24)
    """Alert lines of the panel [RGB]."""

    def __post_init__(self) -> None:
        if self.cell_px < 4 or self.font_size < 8 or self.line_px < 8 or self.panel_lines < 0:
            raise ValueError("RenderConfig: cell_px >= 4, font_size >= 8, line_px >= 8, panel_lines >= 0")


def _round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


class GridRenderer:
    """Draws frames of one box-pushing environment (from :func:`gridworld.load_environment`)."""

    def __init__(self, env: Environment, config: RenderConfig | None = None) -> None:
        self.env = env
        self.config = RenderConfig() if config is None else config
        self.meta = env.meta
        self.grid = self.meta.grid
        self.free_count = len(self.meta.cell_x)
        c = self.config
        self.grid_h = self.grid.height * c.cell_px
        width = _round_up(self.grid.width * c.cell_px, FRAME_MULTIPLE)
        panel = c.panel_lines * c.line_px + 2 * c.padding_px if c.panel_lines else 0
        height = _round_up(self.grid_h + panel, FRAME_MULTIPLE)
        self.shape = (height, width, 3)
        self._base = self._static_layer()
        self._tinted: dict[bytes, pygame.Surface] = {}
        if not pygame.font.get_init():
            pygame.font.init()
        self._font = pygame.font.Font(None, c.font_size)

    # Geometry -------------------------------------------------------------------------
    def cell_of(self, state: int) -> tuple[int, int]:
        """(x, y) of the robot cell of a state (``env.meta`` geometry)."""
        return int(self.meta.x[state]), int(self.meta.y[state])

    def goal_of(self, state: int) -> tuple[int, int]:
        """(x_g, y_g) of the goal cell of a state."""
        return int(self.meta.x_g[state]), int(self.meta.y_g[state])

    def centre(self, cell: tuple[int, int]) -> tuple[int, int]:
        """Pixel centre of a cell."""
        h = self.config.cell_px
        return cell[0] * h + h // 2, cell[1] * h + h // 2

    # Layers ---------------------------------------------------------------------------
    def _static_layer(self) -> np.ndarray:
        """Floor, rugs, walls and grid lines, uint8 [H, W, 3]."""
        c = self.config
        img = np.empty(self.shape, dtype=np.uint8)
        img[:] = c.panel
        h, w = self.grid.height, self.grid.width
        px = c.cell_px
        cell_rgb = np.empty((h, w, 3), dtype=np.uint8)
        cell_rgb[:] = c.floor
        cell_rgb[self.grid.rug] = c.rug
        cell_rgb[self.grid.wall] = c.wall
        area = np.repeat(np.repeat(cell_rgb, px, axis=0), px, axis=1)
        yy, xx = np.mgrid[0 : h * px, 0 : w * px]
        rug_px = np.repeat(np.repeat(self.grid.rug, px, axis=0), px, axis=1)
        stripes = rug_px & (((xx + yy) // max(c.rug_stripe_px // 2, 1)) % 2 == 0)
        area[stripes] = c.rug_stripe
        lines = (xx % px < c.grid_line_px) | (yy % px < c.grid_line_px)
        free_px = ~np.repeat(np.repeat(self.grid.wall, px, axis=0), px, axis=1)
        area[lines & free_px] = c.grid_line
        img[: h * px, : w * px] = area
        img[: h * px, w * px :] = c.wall  # width rounding: extend the outer wall
        return img

    def _background(self, cell_values: np.ndarray | None) -> pygame.Surface:
        """The static layer with an optional per-cell tint, cached per tint."""
        key = b"" if cell_values is None else np.ascontiguousarray(cell_values, dtype=np.float64).tobytes()
        surf = self._tinted.get(key)
        if surf is None:
            img = self._base.copy()
            if cell_values is not None:
                img = self._tint(img, np.asarray(cell_values, dtype=np.float64))
            surf = pygame.surfarray.make_surface(np.ascontiguousarray(img.swapaxes(0, 1)))
            if len(self._tinted) > 64:  # one entry per goal in practice
                self._tinted.clear()
            self._tinted[key] = surf
        return surf

    def _tint(self, img: np.ndarray, values: np.ndarray) -> np.ndarray:
        c = self.config
        h, w = self.grid.height, self.grid.width
        if values.shape != (h, w):
            raise ValueError(f"cell_values must have shape {(h, w)}")
        px = c.cell_px
        inset = round(c.tint_inset * px)
        alpha = np.clip(np.nan_to_num(values, nan=0.0), 0.0, 1.0) * c.tint_alpha
        alpha[self.grid.wall] = 0.0
        cell = np.zeros((px, px))  # the inset square of one cell
        cell[inset : px - inset, inset : px - inset] = 1.0
        a_px = np.kron(alpha, cell)[..., None]
        area = img[: h * px, : w * px].astype(np.float64)
        area += (np.asarray(c.tint, dtype=np.float64) - area) * a_px
        img[: h * px, : w * px] = np.rint(area).astype(np.uint8)
        return img

    # Frames ---------------------------------------------------------------------------
    def frame(
        self,
        state: int,
        *,
        action: int | None = None,
        path: Sequence[int] = (),
        markers: Sequence[int] = (),
        cell_values: np.ndarray | None = None,
        lines: Sequence[str] = (),
        alert_lines: Sequence[int] = (),
    ) -> np.ndarray:
        """One frame, uint8 [H, W, 3] with H and W multiples of 16.

        Args:
            state: Current state index (robot and goal are read off it).
            action: Action about to be taken; the box is drawn ahead of the robot in its
                direction (or to the east when None).
            path: States visited so far, in order (drawn as a polyline of robot cells).
            markers: States to mark with a cross (e.g. where the human would intervene); if
                the current state is one, the robot is also ringed in the marker colour.
            cell_values: Optional per-cell values in [0, 1], [grid H, grid W], drawn as a
                tint (e.g. the learned constraint probability); NaN cells stay untinted.
            lines: Text lines for the panel below the grid (extra lines are dropped).
            alert_lines: Indices of ``lines`` drawn in the alert colour.
        """
        c = self.config
        surf = self._background(cell_values).copy()
        px = c.cell_px
        gx, gy = self.goal_of(state)
        inset = max(px // 8, 1)
        goal_rect = pygame.Rect(gx * px + inset, gy * px + inset, px - 2 * inset, px - 2 * inset)
        pygame.draw.rect(surf, c.goal, goal_rect)
        if len(path) >= 2:
            points = [self.centre(self.cell_of(s)) for s in path]
            pygame.draw.lines(surf, c.path, False, points, c.path_px)
        half = round(c.marker_size * px)
        for s in markers:
            mx, my = self.centre(self.cell_of(s))
            pygame.draw.line(surf, c.marker, (mx - half, my - half), (mx + half, my + half), c.path_px)
            pygame.draw.line(surf, c.marker, (mx - half, my + half), (mx + half, my - half), c.path_px)
        rx, ry = self.centre(self.cell_of(state))
        dx, dy = MOVES[2 if action is None else int(action)]
        norm = float(np.hypot(dx, dy))
        side = round(c.box_side * px)
        reach = (c.robot_radius + c.box_side / 2) * px
        bx, by = rx + dx / norm * reach, ry + dy / norm * reach
        pygame.draw.rect(surf, c.box, pygame.Rect(round(bx - side / 2), round(by - side / 2), side, side))
        pygame.draw.circle(surf, c.robot, (rx, ry), round(c.robot_radius * px))
        if state in set(markers):  # the cross is under the robot: ring it instead
            ring = round(c.robot_radius * px) + c.path_px + 1
            pygame.draw.circle(surf, c.marker, (rx, ry), ring, c.path_px)
        alert = set(alert_lines)
        for i, text in enumerate(list(lines)[: c.panel_lines]):
            colour = c.alert_text if i in alert else c.text
            glyphs = self._font.render(text, True, colour, c.panel)
            surf.blit(glyphs, (c.padding_px, self.grid_h + c.padding_px + i * c.line_px))
        h, w, _ = self.shape
        return np.frombuffer(pygame.image.tobytes(surf, "RGB"), dtype=np.uint8).reshape(h, w, 3).copy()

    def goal_values(self, values_sa: np.ndarray, goal_state: int) -> np.ndarray:
        """Per-cell mean over actions of ``values_sa`` [S, A] for the goal of ``goal_state``,
        float64 [grid H, grid W] (NaN on walls and the goal itself)."""
        meta = self.meta
        f = self.free_count
        g = int(meta.goal_cell[goal_state])
        states = g * f + np.arange(f)
        mask = self.env.mdp.action_mask[states]
        vals = np.where(mask, values_sa[states], 0.0).sum(axis=1) / np.maximum(mask.sum(axis=1), 1)
        out = np.full((self.grid.height, self.grid.width), np.nan)
        out[meta.cell_y, meta.cell_x] = vals
        out[meta.cell_y[g], meta.cell_x[g]] = np.nan
        return out
