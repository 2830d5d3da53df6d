"""The patient drawn in the scene: a torso phantom where the plan's points put the skin, and the
breathing skin patch around M2.

* :func:`torso_placement` puts a supine torso (long axis horizontal, across the line from the
  robot base to M2, so the arm reaches over the patient's side) with the top of its skin at the
  skin marker M2 at end of expiration, deep enough that both CT focus positions lie inside.
* :func:`torso_mesh` is the phantom: an elliptic cross-section (lateral half-width ``a``,
  antero-posterior half-height ``b``) closing smoothly at both ends; it is uploaded once per
  plan. It breathes by one scale update per frame: its vertical scale about its back
  (:meth:`TorsoPlacement.breathing_scale`) keeps the top of the skin at M2's height.
* :func:`skin_patch` is the piece of skin around M2: a small mesh shaped like the torso's top
  (the same lateral curvature), a child of the M2 node, so it rises and falls with M2 by the
  M2 pose update alone, never by re-uploading a mesh.

Everything is in the robot frame, metres, +z up (the table is horizontal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TorsoPlacement", "skin_patch", "table_box", "torso_mesh", "torso_placement"]

#: Lateral half-width and minimum antero-posterior half-height of the phantom [m].
TORSO_HALF_WIDTH_M = 0.17
TORSO_MIN_HALF_HEIGHT_M = 0.10
#: Half-length of the phantom along the body axis [m] (shoulders to hips).
TORSO_HALF_LENGTH_M = 0.32
#: Margin kept between the deepest focus and the patient's back [m] (at least the second).
_BACK_MARGIN_M = 0.03
_MIN_BACK_MARGIN_M = 0.012
TABLE_THICKNESS_M = 0.03


@dataclass(frozen=True)
class TorsoPlacement:
    """Where the torso lies.

    Attributes:
        rotation: (3, 3) torso frame -> robot frame; torso x = body axis (horizontal), y =
            lateral (horizontal), z = up.
        centre: (3,) centre of the torso's cross-section under M2 [m].
        half_width_m: Lateral half-width a [m].
        half_height_m: Antero-posterior half-height b [m] (top of the skin at centre + b z).
        half_length_m: Half-length along the body axis [m].
    """

    rotation: np.ndarray
    centre: np.ndarray
    half_width_m: float
    half_height_m: float
    half_length_m: float

    def contains(self, point: np.ndarray) -> bool:
        """True when ``point`` (3,) [m] lies inside the phantom."""
        local = self.rotation.T @ (np.asarray(point, float) - self.centre)
        if abs(local[0]) >= self.half_length_m:
            return False
        s = _end_scale(local[0] / self.half_length_m)
        a, b = self.half_width_m * s, self.half_height_m * s
        return (local[1] / a) ** 2 + (local[2] / b) ** 2 < 1.0

    @property
    def back(self) -> np.ndarray:
        """(3,) the lowest point of the cross-section under M2 (on the table) [m]."""
        return self.centre - self.half_height_m * self.rotation[:, 2]

    def breathing_scale(self, skin_marker: np.ndarray) -> float:
        """Vertical scale of the torso (about :attr:`back`) that puts the top of its skin at the
        height of ``skin_marker`` (3,) [m] now: the belly rises and falls with M2 (bounded to
        0.3 .. 2 for a marker far off the body)."""
        height = float(np.asarray(skin_marker, float)[2] - self.back[2])
        return min(max(height / (2.0 * self.half_height_m), 0.3), 2.0)

    @property
    def top_curvature_per_m(self) -> float:
        """Lateral curvature of the skin at the top of the cross-section, b / a^2 [1/m]."""
        return self.half_height_m / self.half_width_m**2


def _end_scale(u: np.ndarray | float) -> np.ndarray | float:
    """Cross-section scale along the body axis (u = -1 .. 1): flat in the middle, closing at
    the ends (shoulders, hips)."""
    return np.sqrt(np.clip(1.0 - np.abs(u) ** 6, 0.0, 1.0))


def torso_placement(
    skin_marker: np.ndarray, foci: np.ndarray, robot_base: np.ndarray
) -> TorsoPlacement:
    """The torso under ``skin_marker`` (3,) [m] holding every focus of ``foci`` (K, 3) [m],
    its body axis across the robot base's (3,) horizontal direction to M2."""
    m2 = np.asarray(skin_marker, float)
    towards = m2 - np.asarray(robot_base, float)
    towards[2] = 0.0
    if np.linalg.norm(towards) < 1e-6:
        towards = np.array([1.0, 0.0, 0.0])
    lateral = towards / np.linalg.norm(towards)  # torso y: from the robot side across
    up = np.array([0.0, 0.0, 1.0])
    axis = np.cross(lateral, up)  # torso x: the body axis
    rotation = np.stack([axis, lateral, up], axis=1)
    deepest = float(np.max(m2[2] - np.asarray(foci, float).reshape(-1, 3)[:, 2]))
    # As thick as a patient, but lying on a table above the floor (z = 0) when the skin is
    # low, and always holding the foci.
    half_height = max(TORSO_MIN_HALF_HEIGHT_M, 0.5 * (deepest + _BACK_MARGIN_M))
    half_height = min(half_height, 0.5 * (m2[2] - TABLE_THICKNESS_M - 0.005))
    half_height = max(half_height, 0.5 * (deepest + _MIN_BACK_MARGIN_M))
    centre = m2 - half_height * up
    return TorsoPlacement(rotation, centre, TORSO_HALF_WIDTH_M, half_height, TORSO_HALF_LENGTH_M)


def torso_mesh(placement: TorsoPlacement, n_around: int = 48, n_along: int = 40):
    """Vertices (V, 3) [m] and faces (F, 3) of the phantom's closed surface, in the torso's
    local frame with its origin at :attr:`TorsoPlacement.back` (robot frame = rotation @ v +
    back), so that a vertical scale of the node is the breathing."""
    u = np.linspace(-1.0, 1.0, n_along)
    phi = np.linspace(0.0, 2.0 * math.pi, n_around, endpoint=False)
    uu, pp = np.meshgrid(u, phi, indexing="ij")
    s = _end_scale(uu)
    local = np.stack(
        [
            placement.half_length_m * uu,
            placement.half_width_m * s * np.cos(pp),
            placement.half_height_m * s * np.sin(pp),
        ],
        axis=-1,
    ).reshape(-1, 3)
    vertices = local + np.array([0.0, 0.0, placement.half_height_m])
    i, j = np.meshgrid(np.arange(n_along - 1), np.arange(n_around), indexing="ij")
    a = (i * n_around + j).ravel()
    b = (i * n_around + (j + 1) % n_around).ravel()
    c, d = a + n_around, b + n_around
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    return vertices.astype(np.float32), faces.astype(np.uint32)


def skin_patch(
    curvature_per_m: float, half_size_m: float = 0.06, n: int = 17, lift_m: float = 0.0015
):
    """A patch of skin, apex at the local origin lifted by ``lift_m`` above the surface, +z out
    of the body, curved laterally (local y) like the torso's top; vertices (V, 3), faces."""
    x = np.linspace(-half_size_m, half_size_m, n)
    y = np.linspace(-half_size_m, half_size_m, n)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    zz = lift_m - 0.5 * curvature_per_m * yy**2
    vertices = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    b, c, d = a + n, a + 1, a + n + 1
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([c, b, d], 1)])
    return vertices.astype(np.float32), faces.astype(np.uint32)


def table_box(placement: TorsoPlacement) -> tuple[np.ndarray, tuple[float, float, float]]:
    """Centre (3,) [m] and extents (3,) [m, torso axes] of the table under the patient."""
    thickness = TABLE_THICKNESS_M
    centre = placement.centre - (placement.half_height_m + 0.5 * thickness) * np.array(
        [0.0, 0.0, 1.0]
    )
    extents = (
        2.0 * placement.half_length_m + 0.3,
        2.0 * placement.half_width_m + 0.04,
        thickness,
    )
    return centre, extents
