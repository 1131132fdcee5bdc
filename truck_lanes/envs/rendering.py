"""Top-down rendering of a :class:`~truck_lanes.sim.core.Scene` (docs/environments.md).

The view follows the paper's Fig. 1: the ego truck-semitrailer in green (tractor) and black
(semitrailer), the passenger cars as boxes and arrows for the velocities. It adds the ego's
setpoint lane as a translucent green band and a text line with time, distance and speed.

The camera is centred on the ego and spans :data:`VIEW_LENGTH` metres of road. The frame has a
fixed size (:data:`WIDTH` x :data:`HEIGHT` pixels). The lateral axis is stretched by
:data:`LATERAL_STRETCH` to keep lanes readable, so headings look steeper by that factor.

Pillow draws the frames; the ``"human"`` window uses matplotlib, imported only when a window
is asked for.
"""

from __future__ import annotations

import math
import os
import sys
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from truck_lanes.sim.core import Scene

Color = tuple[int, int, int]

WIDTH = 1200
"""Frame width [px]."""
HEIGHT = 160
"""Frame height [px]; a multiple of 16, so MP4 encoders need not resize."""
VIEW_LENGTH = 220.0
"""Length of road shown, centred on the ego [m]."""
TEXT_BAND = 24
"""Height of the text line at the top [px]."""
ROAD_MARGIN = 12
"""Least off-road margin above and below the road [px]."""
LATERAL_STRETCH = 1.6
"""Lateral over longitudinal scale [-]; roads too wide for the frame get less."""
ARROW_TIME = 0.6
"""Speed arrows are as long as the distance driven in this time [s] (15 m at 25 m/s)."""
DASH_PERIOD = 12.0
"""Lane-marking period [m]: a 3 m dash and a 9 m gap, as on Swedish motorways."""
DASH_LENGTH = 3.0
"""Lane-marking dash length [m]."""
SETPOINT_ALPHA = 0.4
"""Opacity of the setpoint-lane band [-]."""
SETPOINT_WIDTH = 0.3
"""Width of the setpoint-lane band, as a share of the lane width [-]."""

BACKGROUND: Color = (238, 241, 232)
ROAD: Color = (196, 196, 196)
ONCOMING_ROAD: Color = (226, 190, 184)
EDGE: Color = (20, 20, 20)
MARKING: Color = (255, 255, 255)
SETPOINT: Color = (0, 190, 70)
TEXT: Color = (0, 0, 0)
ARROW: Color = (0, 0, 0)
OUTLINE: Color = (0, 0, 0)
BODY_COLORS: dict[str, Color] = {
    "tractor": (0, 150, 60),
    "trailer": (35, 35, 35),
    "car": (45, 105, 205),
    "oncoming": (225, 95, 20),
}
"""Fill colour per :attr:`Scene.kinds` entry; the ego is green and black as in Fig. 1."""


class Renderer:
    """Draws scenes as RGB frames and, for ``human=True``, shows them in a window.

    Args:
        human: Open a window (matplotlib) for :meth:`show`.
        fps: Frames per second of the window; :meth:`show` waits ``1 / fps`` s per frame.

    Raises:
        RuntimeError: ``human=True`` without a display or an interactive matplotlib backend.
        ImportError: ``human=True`` without matplotlib.
    """

    def __init__(self, human: bool = False, fps: int = 10) -> None:
        self.human = human
        self.fps = fps
        self._font = _load_font()
        self._backgrounds: dict[tuple[Any, ...], Image.Image] = {}
        self._plt: Any = None
        self._figure: Any = None
        self._image: Any = None
        if human:
            self._plt = _interactive_pyplot()

    # -- geometry --------------------------------------------------------------------------

    @staticmethod
    def lateral_scale(scene: Scene) -> float:
        """Pixels per metre across the road for ``scene``'s road width [px/m]."""
        usable = HEIGHT - TEXT_BAND - 2 * ROAD_MARGIN
        return min(
            LATERAL_STRETCH * WIDTH / VIEW_LENGTH, usable / (scene.n_lanes * scene.lane_width)
        )

    @staticmethod
    def world_to_pixel(
        scene: Scene, x: np.ndarray | float, y: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Frame coordinates (column, row) [px] of world points (x, y) [m] in ``scene``.

        Larger ``y`` (further left) is drawn higher up, so the road reads like the paper's
        Fig. 1 with traffic driving to the right.
        """
        sx = WIDTH / VIEW_LENGTH
        sy = Renderer.lateral_scale(scene)
        mid_y = 0.5 * (scene.n_lanes - 1) * scene.lane_width
        mid_row = TEXT_BAND + 0.5 * (HEIGHT - TEXT_BAND)
        col = (np.asarray(x, dtype=float) - scene.ego_x) * sx + 0.5 * WIDTH
        row = mid_row - (np.asarray(y, dtype=float) - mid_y) * sy
        return col, row

    # -- drawing ---------------------------------------------------------------------------

    def draw(self, scene: Scene) -> np.ndarray:
        """Draw ``scene`` top-down.

        Args:
            scene: The geometry of one episode, from :meth:`BatchedSim.scene`.

        Returns:
            The frame, ``(HEIGHT, WIDTH, 3)`` uint8 RGB.
        """
        img = self._background(scene).copy()
        draw = ImageDraw.Draw(img)
        self._draw_setpoint(img, scene)
        self._draw_markings(draw, scene)
        boxes = np.asarray(scene.boxes, dtype=float).reshape(-1, 5)
        for box, kind in zip(boxes, scene.kinds, strict=True):
            corners = _box_corners(box)
            col, row = self.world_to_pixel(scene, corners[:, 0], corners[:, 1])
            draw.polygon(
                list(zip(col.tolist(), row.tolist(), strict=True)),
                fill=BODY_COLORS.get(kind, BODY_COLORS["car"]),
                outline=OUTLINE,
            )
        velocities = np.asarray(scene.velocities, dtype=float).reshape(-1, 2)
        for box, kind, vel in zip(boxes, scene.kinds, velocities, strict=True):
            if kind != "trailer":  # one arrow per vehicle: the truck's starts at the tractor
                self._draw_arrow(draw, scene, box, vel)
        speed = float(np.hypot(*velocities[0])) if len(velocities) else 0.0
        draw.text(
            (8, 4),
            f"t = {scene.time:5.1f} s    d = {scene.distance:6.1f} m    v = {speed:4.1f} m/s",
            fill=TEXT,
            font=self._font,
        )
        return np.asarray(img, dtype=np.uint8)

    def _background(self, scene: Scene) -> Image.Image:
        """The road without moving parts (tarmac, oncoming tint, edges), cached per layout."""
        key = (scene.n_lanes, scene.lane_width, tuple(scene.oncoming_lanes))
        cached = self._backgrounds.get(key)
        if cached is not None:
            return cached
        img = Image.new("RGB", (WIDTH, HEIGHT), BACKGROUND)
        draw = ImageDraw.Draw(img)
        lw = scene.lane_width
        for lane in range(scene.n_lanes):
            _, (top, bottom) = self.world_to_pixel(
                scene, 0.0, np.array([lane + 0.5, lane - 0.5]) * lw
            )
            color = ONCOMING_ROAD if lane in scene.oncoming_lanes else ROAD
            draw.rectangle((0, round(top), WIDTH, round(bottom)), fill=color)
        _, (top, bottom) = self.world_to_pixel(
            scene, 0.0, np.array([scene.n_lanes - 0.5, -0.5]) * lw
        )
        for edge in (top, bottom):
            draw.line((0, round(edge), WIDTH, round(edge)), fill=EDGE, width=2)
        self._backgrounds[key] = img
        return img

    def _draw_setpoint(self, img: Image.Image, scene: Scene) -> None:
        """A translucent band along the setpoint lane's centreline."""
        half = 0.5 * SETPOINT_WIDTH * scene.lane_width
        _, (top, bottom) = self.world_to_pixel(
            scene, 0.0, np.array([scene.setpoint_y + half, scene.setpoint_y - half])
        )
        top_i, bottom_i = max(round(top), 0), min(round(bottom), HEIGHT)
        if bottom_i <= top_i:
            return
        region = (0, top_i, WIDTH, bottom_i)
        band = img.crop(region)
        img.paste(Image.blend(band, Image.new("RGB", band.size, SETPOINT), SETPOINT_ALPHA), region)

    def _draw_markings(self, draw: ImageDraw.ImageDraw, scene: Scene) -> None:
        """Dashed lines between lanes, moving with the road."""
        x_left = scene.ego_x - 0.5 * VIEW_LENGTH
        starts = np.arange(
            math.floor(x_left / DASH_PERIOD) * DASH_PERIOD,
            x_left + VIEW_LENGTH + DASH_PERIOD,
            DASH_PERIOD,
        )
        col0, _ = self.world_to_pixel(scene, starts, 0.0)
        col1, _ = self.world_to_pixel(scene, starts + DASH_LENGTH, 0.0)
        for k in range(1, scene.n_lanes):
            _, row = self.world_to_pixel(scene, 0.0, (k - 0.5) * scene.lane_width)
            r = round(float(row))
            for a, b in zip(col0.tolist(), col1.tolist(), strict=True):
                draw.line((a, r, b, r), fill=MARKING, width=2)

    def _draw_arrow(
        self, draw: ImageDraw.ImageDraw, scene: Scene, box: np.ndarray, vel: np.ndarray
    ) -> None:
        """A velocity arrow from the front bumper, ``ARROW_TIME * speed`` metres long."""
        speed = float(np.hypot(vel[0], vel[1]))
        if speed < 1e-6:
            return
        ux, uy = vel[0] / speed, vel[1] / speed
        x0, y0 = box[0] + ux * box[3], box[1] + uy * box[3]
        length = ARROW_TIME * speed
        xs = np.array([x0, x0 + ux * length])
        ys = np.array([y0, y0 + uy * length])
        col, row = self.world_to_pixel(scene, xs, ys)
        draw.line((col[0], row[0], col[1], row[1]), fill=ARROW, width=2)
        # The head in pixel space, so it keeps its shape under the stretched lateral axis.
        dc, dr = col[1] - col[0], row[1] - row[0]
        norm = math.hypot(dc, dr)
        if norm < 1.0:
            return
        dc, dr = dc / norm, dr / norm
        size = min(8.0, norm)
        tip = (col[1], row[1])
        left = (col[1] - size * dc - 0.5 * size * dr, row[1] - size * dr + 0.5 * size * dc)
        right = (col[1] - size * dc + 0.5 * size * dr, row[1] - size * dr - 0.5 * size * dc)
        draw.polygon((tip, left, right), fill=ARROW)

    # -- window ----------------------------------------------------------------------------

    def show(self, frame: np.ndarray) -> None:
        """Show ``frame`` in the window and wait ``1 / fps`` s (``human=True`` only).

        Raises:
            RuntimeError: The renderer was made with ``human=False``.
        """
        if self._plt is None:
            raise RuntimeError("show() needs Renderer(human=True); use draw() for frames")
        plt = self._plt
        if self._figure is None or not plt.fignum_exists(self._figure.number):
            # The frame's own size: the crossing's frames are not the road strip's.
            size = (frame.shape[1] / 100, frame.shape[0] / 100)
            self._figure = plt.figure("truck_lanes", figsize=size, dpi=100)
            ax = self._figure.add_axes((0.0, 0.0, 1.0, 1.0))
            ax.set_axis_off()
            self._image = ax.imshow(frame, interpolation="nearest")
            plt.show(block=False)
        else:
            self._image.set_data(frame)
            self._figure.canvas.draw_idle()
        plt.pause(1.0 / max(self.fps, 1))

    def close(self) -> None:
        """Close the window, if one is open."""
        if self._plt is not None and self._figure is not None:
            self._plt.close(self._figure)
        self._figure = None
        self._image = None


def _box_corners(box: np.ndarray) -> np.ndarray:
    """``(4, 2)`` corners of an oriented box (centre x, centre y, heading, half l, half w)."""
    x, y, heading, hl, hw = box
    c, s = math.cos(heading), math.sin(heading)
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return np.column_stack(
        (x + local[:, 0] * c - local[:, 1] * s, y + local[:, 0] * s + local[:, 1] * c)
    )


def _load_font() -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    """Pillow's bundled font at 15 px (Pillow >= 10.1), else its bitmap font."""
    try:
        return ImageFont.load_default(size=15)
    except TypeError:  # Pillow < 10.1 has no size argument
        return ImageFont.load_default()


def _has_display() -> bool:
    """Whether a window can be opened: on Linux this needs an X11 or Wayland display."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def _interactive_pyplot() -> Any:
    """``matplotlib.pyplot`` with an interactive backend, or a clear error."""
    hint = "use render_mode='rgb_array' to get frames as arrays instead"
    if not _has_display():
        raise RuntimeError(
            f"render_mode='human' needs a display, and none was found "
            f"(DISPLAY and WAYLAND_DISPLAY are unset); {hint}"
        )
    try:
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise ImportError(
            f"render_mode='human' needs matplotlib (pip install matplotlib); or {hint}"
        ) from err
    backend = plt.get_backend().lower()
    if backend in {"agg", "pdf", "ps", "svg", "pgf", "cairo", "template"} or backend.startswith(
        "module://matplotlib_inline"
    ):
        raise RuntimeError(
            f"render_mode='human' needs an interactive matplotlib backend, but "
            f"matplotlib uses {backend!r} (no display?); {hint}"
        )
    plt.ion()
    return plt
