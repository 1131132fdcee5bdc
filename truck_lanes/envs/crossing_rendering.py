"""Top-down rendering of the crossing (TruckCrossing-v0), a :class:`CrossingScene` per frame.

Both roads, the conflict zone they share (tinted), the stop line, the truck as its two bodies
(green tractor, black trailer, as in the other cases), the priority road's cars coloured by
direction, and velocity arrows. Unlike the other cases' strip, the frame keeps one scale on
both axes, since the roads cross at a right angle. The camera follows the truck until the
crossing is in the middle of the frame and then stays.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from truck_lanes.envs.rendering import (
    BACKGROUND,
    BODY_COLORS,
    EDGE,
    MARKING,
    OUTLINE,
    ROAD,
    TEXT,
    TEXT_BAND,
    Renderer,
    _box_corners,
)
from truck_lanes.sim.core import Scene
from truck_lanes.sim.crossing import CrossingScene

CROSSING_WIDTH = 640
"""Frame width [px]."""
CROSSING_HEIGHT = 480
"""Frame height [px]; a multiple of 16, so MP4 encoders need not resize."""
SCALE = 4.0
"""Pixels per metre on both axes [px/m]: 160 m of the truck's road, 114 m of the other."""
LEAD = 60.0
"""The camera centre runs this far ahead of the truck's centre until it reaches the
crossing [m]."""
ZONE: tuple[int, int, int] = (235, 200, 120)
"""Tint of the conflict zone."""
STOP: tuple[int, int, int] = (255, 255, 255)


class CrossingRenderer(Renderer):
    """Draws crossing scenes as RGB frames of :data:`CROSSING_HEIGHT` x :data:`CROSSING_WIDTH`.

    Args:
        human: Open a window (matplotlib) for :meth:`show`.
        fps: Frames per second of the window.
    """

    @staticmethod
    def camera_x(scene: Scene) -> float:
        """The x the frame is centred on [m]."""
        return min(scene.ego_x + LEAD, 0.0)

    @staticmethod
    def world_to_pixel(
        scene: Scene, x: np.ndarray | float, y: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Frame coordinates (column, row) [px] of world points (x, y) [m]; +y is up."""
        mid_row = TEXT_BAND + 0.5 * (CROSSING_HEIGHT - TEXT_BAND)
        col = (np.asarray(x, dtype=float) - CrossingRenderer.camera_x(scene)) * SCALE
        row = mid_row - np.asarray(y, dtype=float) * SCALE
        return col + 0.5 * CROSSING_WIDTH, row

    def draw(self, scene: Scene) -> np.ndarray:
        """Draw ``scene`` (a :class:`CrossingScene`) top-down.

        Returns:
            The frame, ``(CROSSING_HEIGHT, CROSSING_WIDTH, 3)`` uint8 RGB.

        Raises:
            TypeError: ``scene`` is not a crossing's.
        """
        if not isinstance(scene, CrossingScene):
            raise TypeError("CrossingRenderer draws a CrossingScene (from CrossingSim.scene)")
        img = Image.new("RGB", (CROSSING_WIDTH, CROSSING_HEIGHT), BACKGROUND)
        draw = ImageDraw.Draw(img)
        half = 0.5 * scene.lane_width
        edge = scene.road_edge
        big = 1e4
        self._rect(draw, scene, (-big, -half, big, half), ROAD)
        self._rect(draw, scene, (-edge, -big, edge, big), ROAD)
        self._rect(draw, scene, (-edge, -half, edge, half), ZONE)
        # Road edges, broken where the other road crosses.
        for y in (-half, half):
            self._line(draw, scene, (-big, y, -edge, y), EDGE)
            self._line(draw, scene, (edge, y, big, y), EDGE)
        for x in (-edge, edge):
            self._line(draw, scene, (x, -big, x, -half), EDGE)
            self._line(draw, scene, (x, half, x, big), EDGE)
        # The priority road's centre line, dashed, and the stop line.
        for y0 in np.arange(-200.0, 200.0, 12.0):
            if abs(y0) > half + 3.0:
                self._line(draw, scene, (0.0, y0, 0.0, y0 + 3.0), MARKING)
        self._line(draw, scene, (scene.stop_x, -half, scene.stop_x, half), STOP, width=3)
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
            if kind != "trailer":
                self._draw_arrow(draw, scene, box, vel)
        draw.rectangle((0, 0, CROSSING_WIDTH, TEXT_BAND), fill=BACKGROUND)
        speed = float(np.hypot(*velocities[0])) if len(velocities) else 0.0
        draw.text(
            (8, 4),
            f"t = {scene.time:5.1f} s    d = {scene.distance:6.1f} m    v = {speed:4.1f} m/s",
            fill=TEXT,
            font=self._font,
        )
        return np.asarray(img, dtype=np.uint8)

    def _rect(
        self,
        draw: ImageDraw.ImageDraw,
        scene: Scene,
        xyxy: tuple[float, float, float, float],
        color: tuple[int, int, int],
    ) -> None:
        (c0, c1), (r0, r1) = self.world_to_pixel(
            scene, np.array([xyxy[0], xyxy[2]]), np.array([xyxy[1], xyxy[3]])
        )
        box = [max(min(c0, c1), -10), max(min(r0, r1), -10)]
        box += [min(max(c0, c1), CROSSING_WIDTH + 10), min(max(r0, r1), CROSSING_HEIGHT + 10)]
        if box[0] <= box[2] and box[1] <= box[3]:  # else out of the frame
            draw.rectangle(tuple(round(v) for v in box), fill=color)

    def _line(
        self,
        draw: ImageDraw.ImageDraw,
        scene: Scene,
        xyxy: tuple[float, float, float, float],
        color: tuple[int, int, int],
        width: int = 2,
    ) -> None:
        (c0, c1), (r0, r1) = self.world_to_pixel(
            scene, np.array([xyxy[0], xyxy[2]]), np.array([xyxy[1], xyxy[3]])
        )
        clip = np.clip([c0, r0, c1, r1], -10, max(CROSSING_WIDTH, CROSSING_HEIGHT) + 10)
        draw.line(tuple(round(float(v)) for v in clip), fill=color, width=width)
