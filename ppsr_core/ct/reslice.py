"""The oblique CT slice through the planned needle path, windowed for soft tissue (dashboard).

The plane contains the path (entry M2 -> focus) and the direction of the patient's left-right
axis made orthogonal to it, so it shows the body's cross-section along the needle. The image's
columns run along ``u`` (left-right), its rows from the top (outside, above the entry) down
along the path to below the focus; the marker's balls, M2, the focus and the path are painted
on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ppsr_core.ct.dicom import CTVolume
from ppsr_core.errors import InvalidInputError

__all__ = ["SOFT_TISSUE_WINDOW", "PathSlice", "reslice_path", "window"]

#: (level, width) of the soft-tissue window [HU].
SOFT_TISSUE_WINDOW: tuple[float, float] = (40.0, 400.0)

_PATH = (255, 220, 0)
_M2 = (255, 140, 0)
_FOCUS = (255, 40, 40)
_BALL = (0, 220, 255)


@dataclass(frozen=True)
class PathSlice:
    """An RGB slice and where it lies in the CT frame (LPS, metres).

    ``image[r, c]`` is at ``centre + (c - (W-1)/2) * pixel * u + ((H-1)/2 - r) * pixel * v``.
    """

    image: np.ndarray  # (H, W, 3) uint8
    centre_ct_m: np.ndarray
    u: np.ndarray  # image columns (left -> right)
    v: np.ndarray  # image rows, upwards (from the focus towards the entry and beyond)
    pixel_m: float

    @property
    def width_m(self) -> float:
        return float(self.image.shape[1] * self.pixel_m)

    @property
    def height_m(self) -> float:
        return float(self.image.shape[0] * self.pixel_m)

    def pixel_of(self, p_ct_m: np.ndarray) -> tuple[float, float, float]:
        """(row, column, distance from the plane [m]) of a CT point."""
        d = np.asarray(p_ct_m, dtype=float) - self.centre_ct_m
        h, w = self.image.shape[:2]
        col = d @ self.u / self.pixel_m + (w - 1) / 2
        row = (h - 1) / 2 - d @ self.v / self.pixel_m
        normal = np.cross(self.u, self.v)
        return float(row), float(col), float(d @ normal)


def window(hu: np.ndarray, level: float, width: float) -> np.ndarray:
    """HU -> uint8 grey through a window (level, width)."""
    g = (np.asarray(hu, dtype=np.float32) - (level - width / 2)) / width
    return (np.clip(g, 0.0, 1.0) * 255).astype(np.uint8)


def reslice_path(
    vol: CTVolume,
    entry_ct_m: np.ndarray,
    focus_ct_m: np.ndarray,
    *,
    balls_ct_m: np.ndarray | None = None,
    above_m: float = 0.25,
    below_m: float = 0.04,
    half_width_m: float = 0.09,
    pixel_m: float = 0.0008,
    window_hu: tuple[float, float] = SOFT_TISSUE_WINDOW,
) -> PathSlice:
    """The slice through the path entry -> focus (module docstring), with overlays.

    Args:
        vol: The CT volume.
        entry_ct_m, focus_ct_m: The path's ends (M2, focus), LPS [m].
        balls_ct_m: Marker M's balls to paint (their projection, as rings), (4, 3).
        above_m, below_m: How far the slice reaches above the entry / below the focus [m].
        half_width_m: Half of the slice's width [m].
        pixel_m: Pixel size [m].
    """
    e = np.asarray(entry_ct_m, dtype=float)
    f = np.asarray(focus_ct_m, dtype=float)
    d = e - f
    length = float(np.linalg.norm(d))
    if not np.isfinite(length) or length < 1e-4:
        raise InvalidInputError("the path's entry and focus must be distinct finite points")
    v = d / length
    lr = np.array([1.0, 0.0, 0.0])
    u = lr - (lr @ v) * v
    if np.linalg.norm(u) < 1e-6:
        u = np.array([0.0, 1.0, 0.0]) - v[1] * v
    u /= np.linalg.norm(u)
    top, bottom = length + above_m, -below_m
    h = int(np.ceil((top - bottom) / pixel_m))
    w = int(np.ceil(2 * half_width_m / pixel_m))
    centre = f + v * (top + bottom) / 2
    cols = (np.arange(w) - (w - 1) / 2) * pixel_m
    rows = ((h - 1) / 2 - np.arange(h)) * pixel_m
    pts = centre + cols[None, :, None] * u + rows[:, None, None] * v  # (h, w, 3)
    ijk = vol.lps_to_index(pts.reshape(-1, 3))
    hu = ndimage.map_coordinates(
        vol.hu, [ijk[:, 2], ijk[:, 1], ijk[:, 0]], order=1, mode="constant", cval=-1000.0
    ).reshape(h, w)
    grey = window(hu, *window_hu)
    img = np.repeat(grey[:, :, None], 3, axis=2)
    sl = PathSlice(img, centre, u, v, pixel_m)
    # The path: a line of pixels from the entry to the focus.
    for t in np.linspace(0.0, 1.0, max(2, int(length / pixel_m))):
        r, c, _ = sl.pixel_of(f + t * d)
        _dot(img, r, c, 0.6, _PATH)
    if balls_ct_m is not None:
        for b in np.asarray(balls_ct_m, dtype=float).reshape(-1, 3):
            r, c, _ = sl.pixel_of(b)
            _ring(img, r, c, 0.005 / pixel_m, _BALL)
    for p, colour in ((e, _M2), (f, _FOCUS)):
        r, c, _ = sl.pixel_of(p)
        _dot(img, r, c, 0.003 / pixel_m, colour)
    return sl


def _dot(img: np.ndarray, r: float, c: float, radius: float, colour: tuple[int, int, int]) -> None:
    h, w = img.shape[:2]
    rr, cc = np.ogrid[:h, :w]
    mask = (rr - r) ** 2 + (cc - c) ** 2 <= max(radius, 0.6) ** 2
    img[mask] = colour


def _ring(img: np.ndarray, r: float, c: float, radius: float, colour: tuple[int, int, int]) -> None:
    h, w = img.shape[:2]
    rr, cc = np.ogrid[:h, :w]
    d2 = (rr - r) ** 2 + (cc - c) ** 2
    img[(d2 <= radius**2) & (d2 >= (radius - 1.5) ** 2)] = colour
