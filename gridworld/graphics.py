"""Constraint heatmaps of box-pushing maps (the paper's Fig. 2), drawn apart from the model.

:func:`constraint_grid` projects per-(s, a) values onto the grid; :func:`plot_heatmaps`
draws rows of such grids (one row per map; columns True / reactive / proactive) to a PNG
with matplotlib's Agg canvas, never touching pyplot's global state.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from av_clpf.core.domain import Environment

WALL_COLOUR = "#3a3a3a"
"""Walls are drawn in dark grey, outside the colour scale."""


def constraint_grid(env: Environment, values_sa: np.ndarray, threshold: float | None = None) -> np.ndarray:
    """Average per-(s, a) constraint values onto the grid, float64 [H, W] (Fig. 2).

    For each free cell, averages over the goals episodes may use (``env.meta.goal_candidates``)
    and the valid actions of the non-terminal states with the robot in that cell.

    Args:
        env: A box-pushing environment (from :func:`gridworld.load_environment`).
        values_sa: Constraint probabilities or indicators, [S, A].
        threshold: If given, values are first classified as ``values > threshold`` (the
            paper's mu), so cells show the fraction of (goal, action) pairs predicted
            constrained; otherwise probabilities are averaged.

    Returns:
        The grid, NaN on walls (and on free cells without any averaged state).
    """
    meta = env.meta
    grid = meta.grid
    values = np.asarray(values_sa, dtype=np.float64)
    if values.shape != env.mdp.action_mask.shape:
        raise ValueError(f"values_sa must have shape {env.mdp.action_mask.shape}, got {values.shape}")
    if threshold is not None:
        values = (values > threshold).astype(np.float64)
    goal_ok = meta.goal_candidates[meta.goal_cell]
    mask = env.mdp.action_mask & (~env.mdp.terminal & goal_ok)[:, None]
    flat = meta.y * grid.width + meta.x
    total = np.bincount(
        flat, weights=np.where(mask, values, 0.0).sum(axis=1), minlength=grid.height * grid.width
    )
    count = np.bincount(flat, weights=mask.sum(axis=1), minlength=grid.height * grid.width)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    out = out.reshape(grid.height, grid.width)
    out[grid.wall] = np.nan
    return out


def plot_heatmaps(
    rows: list[tuple[str, list[tuple[str, np.ndarray]]]],
    path: str | os.PathLike[str],
    *,
    cell_inches: float = 0.28,
    dpi: int = 150,
) -> Path:
    """Draw a grid of constraint heatmaps and save it as a PNG (Fig. 2).

    Args:
        rows: One entry per map: ``(map name, [(column title, grid [H, W]), ...])``;
            NaN cells are walls.
        path: Output PNG file.
        cell_inches: Size of one grid cell in the figure [inches].
        dpi: Output resolution [dots/inch].

    Returns:
        The written path.
    """
    if not rows or not any(cols for _, cols in rows):
        raise ValueError("plot_heatmaps needs at least one heatmap")
    n_rows = len(rows)
    n_cols = max(len(cols) for _, cols in rows)
    h = max(g.shape[0] for _, cols in rows for _, g in cols)
    w = max(g.shape[1] for _, cols in rows for _, g in cols)
    width, height = n_cols * (w * cell_inches + 0.4) + 1.0, n_rows * (h * cell_inches + 0.5)
    # A fixed layout in inches: constrained layout draws the figure twice (a 5 x 3 figure 1.58 s
    # against 0.52-0.87 s in this layout; ``reproduce box-pushing`` waits for it at the end).
    fig = Figure(figsize=(width, height), dpi=dpi)
    fig.subplots_adjust(
        left=0.35 / width,
        right=1 - 1.05 / width,
        bottom=0.1 / height,
        top=1 - 0.3 / height,
        wspace=0.4 / (w * cell_inches),
        hspace=0.5 / (h * cell_inches),
    )
    FigureCanvasAgg(fig)
    cmap = colormaps["Reds"].with_extremes(bad=WALL_COLOUR)
    axes = fig.subplots(n_rows, n_cols, squeeze=False)
    image = None
    for r, (row_title, cols) in enumerate(rows):
        for c in range(n_cols):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(cols):
                ax.set_axis_off()
                continue
            title, grid = cols[c]
            image = ax.imshow(
                np.ma.masked_invalid(grid), cmap=cmap, vmin=0.0, vmax=1.0, interpolation="nearest"
            )
            ax.set_title(title, fontsize=9)
            if c == 0:
                ax.set_ylabel(row_title, fontsize=9)
    if image is not None:
        bar = fig.add_axes((1 - 0.8 / width, 0.15, 0.15 / width, 0.7))
        fig.colorbar(image, cax=bar, label="P(constrained), goals x actions")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png")
    return out
