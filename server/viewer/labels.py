"""Placing the scene's text labels so that they do not overlap at the default camera.

A label is drawn by Viser at a 3D point with its bottom-left corner there
(``anchor="bottom-left"``), at a constant size on screen. :func:`place_labels` projects every
label's anchor with a pinhole :class:`ViewCamera`, estimates each text's box on screen
(:func:`text_box_px`) and, greedily in priority order, picks for each label the first of a set
of candidate offsets (right-above, right-below, left-above, left-below, further out each round)
whose box overlaps neither a box already placed nor another label's anchor point. The chosen
offsets come back as world vectors at each anchor's depth, which the scene adds to the
anchor (in the parent's frame).

:func:`boxes_overlap` is what the tests check the result with.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = [
    "CHAR_WIDTH_PX",
    "LINE_HEIGHT_PX",
    "LabelSpec",
    "ViewCamera",
    "boxes_overlap",
    "place_labels",
    "text_box_px",
]

#: Text metrics of a Viser label at ``font_screen_scale = 1`` (measured on screenshots of the
#: dashboard in Chromium: ~7 px per character of the sans-serif font, 17 px per line with the
#: label's padding), rounded up so that the estimated boxes hold the drawn ones.
CHAR_WIDTH_PX = 8.0
LINE_HEIGHT_PX = 19.0
#: Gap between a label's anchor point and its box [px].
_GAP_PX = 7.0
_MARGIN_PX = 3.0


@dataclass(frozen=True)
class ViewCamera:
    """A pinhole camera: ``position``, ``look_at``, ``up`` (3,) [m], vertical ``fov`` [rad],
    and a viewport of ``width`` x ``height`` pixels."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float
    width: int = 1280
    height: int = 720

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(right, up, forward)`` unit vectors of the camera."""
        return self._basis

    @cached_property
    def _basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        forward = np.asarray(self.look_at, float) - np.asarray(self.position, float)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, np.asarray(self.up, float))
        if np.linalg.norm(right) < 1e-9:
            right = np.cross(forward, [1.0, 0.0, 0.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return right, up, forward

    def focal_px(self) -> float:
        """Focal length in pixels (vertical)."""
        return 0.5 * self.height / math.tan(0.5 * self.fov)

    def project(self, point: Sequence[float]) -> tuple[float, float, float]:
        """``(x, y, depth)``: pixel coordinates (x right, y down, origin top-left), depth [m]."""
        right, up, forward = self.basis()
        d = np.asarray(point, float) - np.asarray(self.position, float)
        depth = float(d @ forward)
        f = self.focal_px()
        z = max(depth, 1e-6)
        return (
            0.5 * self.width + f * float(d @ right) / z,
            0.5 * self.height - f * float(d @ up) / z,
            depth,
        )

    def pixel_to_world(self, depth: float, dx_px: float, dy_px: float) -> np.ndarray:
        """The world vector, at ``depth``, that moves a point by (dx, dy) pixels (y down)."""
        right, up, _ = self.basis()
        scale = max(depth, 1e-6) / self.focal_px()
        return scale * (dx_px * right - dy_px * up)


@dataclass(frozen=True)
class LabelSpec:
    """A label to place: its anchor (3,) [m, world], its text and its font scale."""

    anchor: tuple[float, float, float]
    text: str
    scale: float = 1.0


def text_box_px(text: str, scale: float = 1.0) -> tuple[float, float]:
    """Estimated ``(width, height)`` of a label's box on screen [px]."""
    return CHAR_WIDTH_PX * scale * max(len(text), 1), LINE_HEIGHT_PX * scale


Box = tuple[float, float, float, float]  # x0, y0, x1, y1 (pixels, y down)


def boxes_overlap(a: Box, b: Box, margin: float = 0.0) -> bool:
    """True when the two pixel boxes overlap (closer than ``margin``)."""
    return not (
        a[2] + margin <= b[0]
        or b[2] + margin <= a[0]
        or a[3] + margin <= b[1]
        or b[3] + margin <= a[1]
    )


def _candidates(w: float, h: float) -> list[tuple[float, float]]:
    """Offsets of the box's bottom-left corner from the anchor [px, y down], best first."""
    out = []
    for ring in (1.0, 2.2, 3.6, 5.2):
        g = _GAP_PX * ring
        out += [
            (g, -g),  # right, above
            (g, g + h),  # right, below
            (-g - w, -g),  # left, above
            (-g - w, g + h),  # left, below
            (-0.5 * w, -g - 0.6 * h * (ring - 1.0)),  # centred, above
            (-0.5 * w, g + h + 0.6 * h * (ring - 1.0)),  # centred, below
        ]
    return out


def place_labels(
    labels: Mapping[str, LabelSpec], camera: ViewCamera
) -> tuple[dict[str, np.ndarray], dict[str, Box]]:
    """Offsets (world vectors, added to each anchor) and the resulting boxes on screen.

    Labels are placed in the mapping's order (put the most important first). A label whose
    every candidate overlaps takes the candidate that overlaps least.
    """
    projected = {k: camera.project(spec.anchor) for k, spec in labels.items()}
    anchors = {k: (p[0], p[1]) for k, p in projected.items()}
    placed: dict[str, Box] = {}
    offsets: dict[str, np.ndarray] = {}
    for key, spec in labels.items():
        x, y, depth = projected[key]
        w, h = text_box_px(spec.text, spec.scale)
        best: tuple[float, Box, tuple[float, float]] | None = None
        for dx, dy in _candidates(w, h):
            box = (x + dx, y + dy - h, x + dx + w, y + dy)
            cost = sum(_overlap_area(box, other) for other in placed.values())
            cost += sum(
                400.0
                for other, (ax, ay) in anchors.items()
                if other != key
                and box[0] - 4 <= ax <= box[2] + 4
                and box[1] - 4 <= ay <= box[3] + 4
            )
            if best is None or cost < best[0]:
                best = (cost, box, (dx, dy))
            if cost == 0.0:
                break
        assert best is not None
        placed[key] = best[1]
        offsets[key] = camera.pixel_to_world(depth, *best[2])
    return offsets, placed


def _overlap_area(a: Box, b: Box) -> float:
    m = _MARGIN_PX
    w = min(a[2], b[2]) - max(a[0], b[0]) + m
    h = min(a[3], b[3]) - max(a[1], b[1]) + m
    return max(w, 0.0) * max(h, 0.0)
