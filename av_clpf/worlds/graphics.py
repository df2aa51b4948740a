"""Drawing the highway-env AV world: the scene around the ego and the MB-CLPF overlay.

Model and view apart (highway-env's ``road/graphics.py`` habit): frames are H x W x 3 uint8
arrays; writing a video is someone else's job. Only what is on screen is drawn: the lanes come
from the network's lane grid (:meth:`SumoRoadNetwork.lanes_in_box`), never from a scan of the
whole network, and lane outlines are precomputed once per network.

The overlay (paper Section VI-A-2 state and Algorithm 1's learned model) is a text panel with
the discrete state ``(goal, approach/junction id, o, pr, s, x)``, the action's name, the learned
constraint probability C-hat(s, a) of the chosen action, and the simulated human's intervention
probability P(f = 1 | s) (eqs. 4, 5), with a red marker and a ring around the ego where it
exceeds 1/2 (where the human would have intervened).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame  # noqa: E402
from highway_env.road.graphics import WorldSurface  # noqa: E402
from highway_env.vehicle.graphics import VehicleGraphics  # noqa: E402

from av_clpf.worlds.highway import HighwayConfig, SumoRoadNetwork  # noqa: E402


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

    def __init__(self, network: SumoRoadNetwork, config: HighwayConfig, size: tuple[int, int] | None = None):
        pygame.font.init()
        self.network = network
        self.width, self.height = size or (config.screen_width, config.screen_height)
        self.surface = WorldSurface((self.width, self.height), 0, pygame.Surface((self.width, self.height)))
        self.surface.scaling = config.scaling
        self.surface.centering_position = [0.5, 0.5]
        self.font = pygame.font.Font(None, FONT_SIZE)
        self._shapes: dict = {}

    def _shape(self, key):
        shape = self._shapes.get(key)
        if shape is None:
            lane = self.network.lanes[key]
            left, right = _outline(lane.points, lane.width)
            shape = (np.vstack([left, right[::-1]]), left, right, lane.points)
            self._shapes[key] = shape
        return shape

    def render(self, road, ego, overlay: dict | None = None) -> np.ndarray:
        """One frame centred on the ego, H x W x 3 uint8."""
        surf = self.surface
        surf.move_display_window_to(ego.position)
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
        if overlay:
            draw_overlay(surf, ego, overlay, self.font)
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


def draw_overlay(surface: WorldSurface, ego, overlay: dict, font) -> None:
    """Text panel (``overlay["lines"]``); a red marker and ring if ``overlay["intervene"]`` (the
    human would intervene) or ``overlay["intervening"]`` (the human brakes now)."""
    lines = list(overlay.get("lines", ()))
    acting = bool(overlay.get("intervening", False))
    alert = acting or bool(overlay.get("intervene", False))
    if acting:
        lines.append("HUMAN INTERVENES: BRAKING")
    elif alert:
        lines.append("HUMAN WOULD INTERVENE")
    rendered = [
        font.render(t, True, PALETTE.alert if (alert and i == len(lines) - 1) else PALETTE.text)
        for i, t in enumerate(lines)
    ]
    if not rendered:
        return
    w = max(r.get_width() for r in rendered) + 2 * PANEL_MARGIN
    h = sum(r.get_height() for r in rendered) + 2 * PANEL_MARGIN
    panel = pygame.Surface((w, h), pygame.SRCALPHA)
    panel.fill(PALETTE.panel)
    surface.blit(panel, (0, 0))
    y = PANEL_MARGIN
    for r in rendered:
        surface.blit(r, (PANEL_MARGIN, y))
        y += r.get_height()
    if alert:
        center = surface.vec2pix(ego.position)
        pygame.draw.circle(surface, PALETTE.alert, center, max(surface.pix(RING_RADIUS), 4), 3)


__all__ = ["PALETTE", "Palette", "SceneRenderer", "draw_overlay", "overlay_lines"]
