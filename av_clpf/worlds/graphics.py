"""Drawing the highway-env AV world: the scene around the ego and the MB-CLPF overlay.

Model and view apart (highway-env's ``road/graphics.py`` habit): frames are H x W x 3 uint8
arrays; writing a video is someone else's job. Only what is on screen is drawn: the lanes come
from the network's lane grid (:meth:`SumoRoadNetwork.lanes_in_box`), never from a scan of the
whole network, and lane outlines are precomputed once per network.

The camera (:class:`Camera`) frames the ego and the junction ahead of it (the end of its lane),
zoomed so that both fit with a margin, between ``min_scaling`` and ``max_scaling`` px/m, and eases
toward each new view so that the picture does not jump when the ego changes lanes.

The overlay (paper Section VI-A-2 state and Algorithm 1's learned model) is a text panel with
the discrete state ``(goal, approach/junction id, o, pr, s, x)``, the action's name, the learned
constraint probability C-hat(s, a) of the chosen action, and the simulated human's intervention
probability P(f = 1 | s) (eqs. 4, 5), with a red marker and a ring around the ego where it
exceeds 1/2 (where the human would have intervened). A legend (:data:`LEGEND`) under it says
what the paper's abbreviations and the colours mean.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402
from highway_env.road.graphics import WorldSurface  # noqa: E402
from highway_env.vehicle.graphics import VehicleGraphics  # noqa: E402

from av_clpf.worlds.road_network import HighwayConfig, SumoRoadNetwork  # noqa: E402


@dataclass(frozen=True)
class CameraConfig:
    """Where the view looks and how far it zooms."""

    lookahead: float = 40.0
    """The view reaches at most this far ahead of the ego toward the junction ahead [m]."""
    beyond: float = 12.0
    """... and this far past that point, so that the junction itself is in view [m]."""
    behind: float = 5.0
    """Road kept in view behind the ego's centre [m]."""
    margin: float = 6.0
    """Space kept on every side of that stretch of road [m]."""
    min_scaling: float = 6.0
    """Widest zoom: a 5 m car is at least 30 px long [px/m]."""
    max_scaling: float = 10.0
    """Closest zoom, when the ego is at the junction [px/m]."""
    easing: float = 0.35
    """Share of the way from the last view to the new one each frame moves [-]; 1: no easing."""
    reset_distance: float = 60.0
    """A new view this far from the last one is jumped to (a new episode) [m]."""

    def __post_init__(self) -> None:
        if min(self.lookahead, self.margin, self.min_scaling, self.reset_distance) <= 0:
            raise ValueError("lookahead, margin, min_scaling and reset_distance must be positive")
        if min(self.beyond, self.behind) < 0:
            raise ValueError("beyond and behind must be >= 0")
        if self.max_scaling < self.min_scaling or not 0 < self.easing <= 1:
            raise ValueError("need min_scaling <= max_scaling and easing in (0, 1]")


@dataclass(frozen=True)
class Palette:
    """Colours of the scene and the overlay [RGB]."""

    ground: tuple[int, int, int] = (92, 120, 84)
    asphalt: tuple[int, int, int] = (70, 70, 74)
    junction: tuple[int, int, int] = (82, 82, 86)
    border: tuple[int, int, int] = (235, 235, 235)
    divider: tuple[int, int, int] = (160, 160, 160)
    panel: tuple[int, int, int, int] = (0, 0, 0, 170)
    text: tuple[int, int, int] = (255, 255, 255)
    alert: tuple[int, int, int] = (230, 30, 30)
    ok: tuple[int, int, int] = (120, 220, 120)
    signal_green: tuple[int, int, int] = (40, 220, 40)
    signal_red: tuple[int, int, int] = (230, 40, 40)
    signal_yellow: tuple[int, int, int] = (240, 210, 30)
    stop_sign: tuple[int, int, int] = (250, 250, 250)


PALETTE = Palette()
FONT_SIZE = 20
"""Overlay text height [px]."""
LEGEND_FONT_SIZE = 16
"""Legend text height [px]."""
LEGEND = (
    "o: junction ahead obstructed (1) or clear (0)    pr: the ego has right of way, or green (1)",
    "s: speed level (0 stopped)    x: position bin toward the stop line (x = last: at the line)",
    "C-hat(s,a): learned probability that the action is constrained    P(human intervenes): eqs. 4-5",
    "green car: the ego    stop bar: white stop sign, red/yellow/green signal    red ring: human brakes",
)
"""What the overlay's abbreviations (the paper's state tuple, Section VI-A-2) and colours mean."""
PANEL_MARGIN = 6
"""Overlay panel padding [px]."""
RING_RADIUS = 5.0
"""Radius of the intervention ring around the ego [m]."""
STOP_BAR_WIDTH = 0.6
"""Stop-line bar thickness [m]."""


def _outline(points: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Left and right boundary polylines of a centre line (per-vertex averaged normals)."""
    d = np.diff(points, axis=0)
    n = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    normal = np.stack([-n[:, 1], n[:, 0]], axis=1)
    vert = np.vstack([normal[:1], (normal[:-1] + normal[1:]) / 2, normal[-1:]])
    vert /= np.maximum(np.hypot(vert[:, 0], vert[:, 1]), 1e-9)[:, None]
    return points - vert * width / 2, points + vert * width / 2


class SceneRenderer:
    """Draws the road around the ego, the vehicles and an optional overlay.

    Args:
        network: The highway-env network.
        config: Screen size [px] and scaling [px/m].
        size: (width, height) [px] overriding the config's screen.
    """

    def __init__(
        self,
        network: SumoRoadNetwork,
        config: HighwayConfig,
        size: tuple[int, int] | None = None,
        camera: CameraConfig | None = None,
    ):
        pygame.font.init()
        self.network = network
        self.width, self.height = size or (config.screen_width, config.screen_height)
        self.surface = WorldSurface((self.width, self.height), 0, pygame.Surface((self.width, self.height)))
        self.surface.scaling = config.scaling
        self.surface.centering_position = [0.5, 0.5]
        self.font = pygame.font.Font(None, FONT_SIZE)
        self.legend_font = pygame.font.Font(None, LEGEND_FONT_SIZE)
        self.camera = Camera(camera or CameraConfig())
        self._shapes: dict = {}

    def _shape(self, key):
        shape = self._shapes.get(key)
        if shape is None:
            lane = self.network.lanes[key]
            left, right = _outline(lane.points, lane.width)
            shape = (np.vstack([left, right[::-1]]), left, right, lane.points)
            self._shapes[key] = shape
        return shape

    def ahead(self, ego) -> np.ndarray | None:
        """The end of the ego's lane (the stop line of the junction ahead, or the junction's exit
        when the ego is inside it), None off the network."""
        lane = self.network.lanes.get(tuple(ego.lane_index)) if ego.lane_index is not None else None
        return None if lane is None else np.asarray(lane.points[-1], np.float64)

    def render(self, road, ego, overlay: dict | None = None, ahead: np.ndarray | None = None) -> np.ndarray:
        """One frame of the ego and the junction ahead (:class:`Camera`), H x W x 3 uint8.

        Args:
            road: The road whose vehicles are drawn.
            ego: The ego vehicle.
            overlay: ``{"lines": [...], "intervene", "intervening", "legend"}`` (:func:`draw_overlay`).
            ahead: The point ahead to frame [m] (default :meth:`ahead`).
        """
        surf = self.surface
        text = overlay_panel(overlay, self.font) if overlay else None
        with_legend = bool(overlay) and overlay.get("legend", True)
        legend = legend_panel(self.width, self.legend_font) if with_legend else None
        top = text.get_height() if text is not None else 0
        bottom = legend.get_height() if legend is not None else 0
        viewport = (float(self.width), float(max(self.height - top - bottom, 16)))
        centre, surf.scaling = self.camera.view(
            np.asarray(ego.position, np.float64), self.ahead(ego) if ahead is None else ahead, viewport
        )
        # the view's centre goes to the middle of the band between the panels
        surf.centering_position = [0.5, (top + viewport[1] / 2) / self.height]
        surf.move_display_window_to(centre)
        scale = surf.scaling
        origin = np.asarray(surf.origin, dtype=np.float64)
        surf.fill(PALETTE.ground)
        lo = origin
        hi = origin + np.array([self.width, self.height]) / scale
        keys = self.network.lanes_in_box(lo, hi)
        conns = self.network.connections
        edge_keys = [k for k in keys if k not in conns]
        conn_keys = [k for k in keys if k in conns]
        for k in conn_keys:
            poly = (self._shape(k)[0] - origin) * scale
            pygame.draw.polygon(surf, PALETTE.junction, poly.tolist())
        for k in edge_keys:
            poly = (self._shape(k)[0] - origin) * scale
            pygame.draw.polygon(surf, PALETTE.asphalt, poly.tolist())
        for k in edge_keys:
            _, left, right, pts = self._shape(k)
            lane = self.network.lanes[k]
            n = len(self.network.graph[k[0]][k[1]])
            pygame.draw.lines(
                surf,
                PALETTE.border if k[2] == 0 else PALETTE.divider,
                False,
                ((left - origin) * scale).tolist(),
                1,
            )
            if k[2] == n - 1:
                pygame.draw.lines(surf, PALETTE.border, False, ((right - origin) * scale).tolist(), 1)
            color = self._stop_color(k, road.time)
            if color is not None:
                bar = np.array([left[-1], right[-1]])
                pygame.draw.line(
                    surf, color, *((bar - origin) * scale).tolist(), max(int(STOP_BAR_WIDTH * scale), 1)
                )
            del lane, pts
        for v in road.vehicles:
            if v is not ego:
                VehicleGraphics.display(v, surf, offscreen=True)
        VehicleGraphics.display(ego, surf, offscreen=True)
        if text is not None:
            surf.blit(text, (0, 0))
        if legend is not None:
            surf.blit(legend, (0, self.height - bottom))
        if overlay and alerting(overlay):
            center = surf.vec2pix(ego.position)
            pygame.draw.circle(surf, PALETTE.alert, center, max(surf.pix(RING_RADIUS), 4), 3)
        return np.ascontiguousarray(np.moveaxis(pygame.surfarray.array3d(surf), 0, 1))

    def _stop_color(self, lane_key, t: float):
        """Stop-bar colour at an edge lane's end: the signal of its first connection, white for a
        stop sign, none otherwise."""
        options = self.network.connections_from.get(lane_key)
        if not options:
            return None
        conn = options[0]
        if conn.tls:
            letter = self.network.tls_state(conn.tls, conn.tl_index, t)
            if letter in "Gg":
                return PALETTE.signal_green
            if letter in "y":
                return PALETTE.signal_yellow
            if letter in "ru":
                return PALETTE.signal_red
            return None
        if conn.state in "sw":
            return PALETTE.stop_sign
        return None


class Camera:
    """The view of :class:`SceneRenderer`: a centre [m] and a zoom [px/m] that frame the road
    from just behind the ego to just past a point ahead of it (module docstring), eased from
    frame to frame.

    Args:
        config: Reach, margins and zoom limits.
    """

    def __init__(self, config: CameraConfig) -> None:
        self.cfg = config
        self._last: tuple[np.ndarray, float] | None = None

    def target(
        self, ego: np.ndarray, ahead: np.ndarray | None, viewport: tuple[float, float]
    ) -> tuple[np.ndarray, float]:
        """The view without easing: centre [m] and zoom [px/m] for a (width, height) [px] viewport."""
        cfg = self.cfg
        offset = np.zeros(2) if ahead is None else np.asarray(ahead, np.float64) - ego
        reach = float(np.hypot(*offset))
        u = offset / reach if reach > 1e-6 else np.zeros(2)
        reach = min(reach, cfg.lookahead)
        front, back = ego + u * (reach + cfg.beyond), ego - u * cfg.behind
        extent = np.abs(front - back) + 2 * cfg.margin
        scaling = min(viewport[0] / extent[0], viewport[1] / extent[1])
        return (front + back) / 2, float(np.clip(scaling, cfg.min_scaling, cfg.max_scaling))

    def view(
        self, ego: np.ndarray, ahead: np.ndarray | None, viewport: tuple[float, float]
    ) -> tuple[np.ndarray, float]:
        """The view of this frame: eased toward :meth:`target` (jumped to after a reset)."""
        centre, scaling = self.target(ego, ahead, viewport)
        last = self._last
        if last is not None and float(np.hypot(*(centre - last[0]))) < self.cfg.reset_distance:
            k = self.cfg.easing
            centre = last[0] + k * (centre - last[0])
            scaling = last[1] + k * (scaling - last[1])
        self._last = (centre, scaling)
        return centre, scaling


def overlay_lines(
    environment, grounding, state: int, action: int, c_hat: float | None, p_intervene: float
) -> list[str]:
    """The overlay's text lines for one decision (an AV environment and its grounding)."""
    from av_clpf.road.actions import ACTION_NAMES

    ps = environment.meta.paper_state(np.array([state]))
    graph = grounding.graph
    goal = graph.junction_ids[int(ps["goal"][0])]
    junction = graph.junction_ids[int(ps["id"][0])]
    speed = grounding.levels[int(ps["s"][0])]
    chat = "-" if c_hat is None else f"{c_hat:.2f}"
    return [
        f"goal {goal}   approach {int(ps['approach'][0])} -> junction {junction}",
        f"o={int(ps['o'][0])}  pr={int(ps['pr'][0])}  s={int(ps['s'][0])} ({speed:g} m/s)  "
        f"x={int(ps['x'][0])}/{grounding.layout.num_positions - 1}",
        f"action {ACTION_NAMES[int(action)]}   C-hat(s,a) = {chat}",
        f"P(human intervenes) = {p_intervene:.2f}",
    ]


def alerting(overlay: dict) -> bool:
    """The overlay marks the ego: the human would intervene (``intervene``) or brakes now
    (``intervening``)."""
    return bool(overlay.get("intervening", False)) or bool(overlay.get("intervene", False))


def overlay_panel(overlay: dict, font) -> pygame.Surface | None:
    """The text panel of ``overlay["lines"]``, with a last red line when :func:`alerting`; None
    without lines."""
    lines = list(overlay.get("lines", ()))
    alert = alerting(overlay)
    if overlay.get("intervening", False):
        lines.append("HUMAN INTERVENES: BRAKING")
    elif alert:
        lines.append("HUMAN WOULD INTERVENE")
    return _panel(lines, font, red_last=alert)


def legend_panel(width: int, font, lines: tuple[str, ...] = LEGEND) -> pygame.Surface:
    """The legend (:data:`LEGEND`) as a panel ``width`` px wide."""
    panel = _panel(list(lines), font, width=width)
    assert panel is not None
    return panel


def _panel(lines: list[str], font, red_last: bool = False, width: int | None = None) -> pygame.Surface | None:
    rendered = [
        font.render(t, True, PALETTE.alert if (red_last and i == len(lines) - 1) else PALETTE.text)
        for i, t in enumerate(lines)
    ]
    if not rendered:
        return None
    w = width or max(r.get_width() for r in rendered) + 2 * PANEL_MARGIN
    h = sum(r.get_height() for r in rendered) + 2 * PANEL_MARGIN
    panel = pygame.Surface((w, h), pygame.SRCALPHA)
    panel.fill(PALETTE.panel)
    y = PANEL_MARGIN
    for r in rendered:
        panel.blit(r, (PANEL_MARGIN, y))
        y += r.get_height()
    return panel


__all__ = [
    "LEGEND",
    "PALETTE",
    "Camera",
    "CameraConfig",
    "Palette",
    "SceneRenderer",
    "alerting",
    "legend_panel",
    "overlay_lines",
    "overlay_panel",
]
