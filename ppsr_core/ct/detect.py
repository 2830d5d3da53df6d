"""Find marker M's four balls and the skin marker M2 in a CT volume, with sub-voxel centres.

1. Threshold (``threshold_hu``) and label the connected bright objects
   (``scipy.ndimage.label``); objects larger than a ball in any direction (bone, the needle,
   streaks) are reported as "other bright objects" and not fitted.
2. Fit each remaining object with a partial-volume sphere model by least squares
   (``scipy.optimize.least_squares``): voxel value = local background + amplitude x the
   fraction of the voxel inside the sphere, that fraction computed exactly along the slice
   normal (the sphere's chord through the slice thickness) and averaged over 4 x 4 points in
   the pixel. The local background is a grey-level opening of the window (it removes the ball
   and keeps the skin-air edge under M2). Parameters: centre, radius, amplitude, offset.
3. Classify by the fitted radius: marker M's ball (:data:`~ppsr_core.marker.BALL_RADIUS_M`
   +-25 %), M2 (:data:`~ppsr_core.ct.phantom.M2_RADIUS_M` +-35 %), else other.

An intensity-weighted centroid is biased by partial volume and slice aliasing (up to a few
tenths of a mm with 2.5 mm slices); the model fit is not (``docs/ct.md``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage, optimize

from ppsr_core.ct.dicom import CTVolume
from ppsr_core.errors import FiducialMatchError, MarkerDetectionError, RegistrationError
from ppsr_core.marker import BALL_RADIUS_M, MARKER_BALLS_M

__all__ = ["DEFAULT_THRESHOLD_HU", "Detection", "DetectedObject", "detect_markers"]

#: Threshold of the bright objects [HU]: above bone marrow and soft tissue, below the balls.
DEFAULT_THRESHOLD_HU: float = 1000.0
#: Relative tolerance of the fitted radius of marker M's balls and of M2.
BALL_RADIUS_RTOL: float = 0.25
M2_RADIUS_RTOL: float = 0.35
_N_SUB = 4


def _m2_radius() -> float:
    from ppsr_core.ct.phantom import M2_RADIUS_M

    return M2_RADIUS_M


@dataclass(frozen=True)
class DetectedObject:
    """One bright object: a fitted ball (centre, radius, quality) or another object (size)."""

    kind: str  # "ball", "m2" or "other"
    centre_ct_m: np.ndarray
    radius_mm: float | None
    quality: float | None  # RMS fit residual / amplitude (0 = perfect)
    size_mm: tuple[float, float, float]
    n_voxels: int
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "centre_ct_m": self.centre_ct_m.tolist(),
            "radius_mm": self.radius_mm,
            "quality": self.quality,
            "size_mm": list(self.size_mm),
            "n_voxels": self.n_voxels,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class Detection:
    """The result: marker M's balls (any order), M2, and everything that was found."""

    balls_ct_m: np.ndarray  # (4, 3)
    balls: tuple[DetectedObject, ...]
    m2: DetectedObject | None
    objects: tuple[DetectedObject, ...]
    threshold_hu: float

    @property
    def m2_ct_m(self) -> np.ndarray:
        if self.m2 is None:
            raise MarkerDetectionError("no skin marker M2 was found")
        return self.m2.centre_ct_m

    def report(self) -> dict[str, Any]:
        """JSON-ready detection report."""
        return {
            "threshold_hu": self.threshold_hu,
            "balls": [b.to_dict() for b in self.balls],
            "m2": None if self.m2 is None else self.m2.to_dict(),
            "n_objects": len(self.objects),
            "summary": summarize(self.objects),
            "objects": [o.to_dict() for o in self.objects],
        }


def summarize(objects: tuple[DetectedObject, ...] | list[DetectedObject]) -> str:
    """'4 balls of 5 mm radius, 1 skin marker of 2.5 mm radius and 2 other bright objects'."""
    n_b = sum(o.kind == "ball" for o in objects)
    n_m = sum(o.kind == "m2" for o in objects)
    n_o = sum(o.kind == "other" for o in objects)
    parts = [
        f"{n_b} ball(s) of {BALL_RADIUS_M * 1e3:g} mm radius",
        f"{n_m} skin marker ball(s) of {_m2_radius() * 1e3:g} mm radius",
        f"{n_o} other bright object(s)",
    ]
    text = ", ".join(parts[:2]) + " and " + parts[2]
    others = [o for o in objects if o.kind == "other"]
    if others:
        big = max(others, key=lambda o: o.n_voxels)
        sx, sy, sz = big.size_mm
        why = f", {big.reason}" if big.reason else ""
        text += f" (largest {sx:.0f} x {sy:.0f} x {sz:.0f} mm{why})"
    return text


def _coverage(
    pts: tuple[np.ndarray, np.ndarray, np.ndarray],
    c: np.ndarray,
    r: float,
    step: np.ndarray,
) -> np.ndarray:
    """Fraction of each voxel (centres ``pts`` in grid mm) inside the sphere (c, r)."""
    x, y, z = pts
    sub = (np.arange(_N_SUB) + 0.5) / _N_SUB - 0.5
    dx = x[:, None] + sub[None, :] * step[0] - c[0]  # (n, s)
    dy = y[:, None] + sub[None, :] * step[1] - c[1]
    rho2 = dx[:, :, None] ** 2 + dy[:, None, :] ** 2  # (n, s, s)
    h = np.sqrt(np.clip(r * r - rho2, 0.0, None))
    z0 = (z - step[2] / 2 - c[2])[:, None, None]
    z1 = (z + step[2] / 2 - c[2])[:, None, None]
    ov = np.clip(np.minimum(z1, h) - np.maximum(z0, -h), 0.0, None)
    return ov.mean(axis=(1, 2)) / step[2]


def _fit_object(
    vol: CTVolume, sl: tuple[slice, slice, slice], r_guess: float
) -> tuple[np.ndarray, float, float, float] | None:
    """Fit the sphere model in a window around ``sl``. Returns (centre grid-mm, r, A, quality)."""
    step = np.asarray(vol.spacing_mm, dtype=float)
    nk, nj, ni = vol.shape
    pad = (r_guess + 3.0) / step  # voxels of margin per axis (i, j, k)
    lo_k = max(sl[0].start - int(np.ceil(pad[2])), 0)
    hi_k = min(sl[0].stop + int(np.ceil(pad[2])), nk)
    lo_j = max(sl[1].start - int(np.ceil(pad[1])), 0)
    hi_j = min(sl[1].stop + int(np.ceil(pad[1])), nj)
    lo_i = max(sl[2].start - int(np.ceil(pad[0])), 0)
    hi_i = min(sl[2].stop + int(np.ceil(pad[0])), ni)
    win = vol.hu[lo_k:hi_k, lo_j:hi_j, lo_i:hi_i].astype(np.float64)
    if min(win.shape) < 2:
        return None
    size = tuple(
        max(3, 2 * int(np.ceil((r_guess + 1.5) / s)) + 1) for s in (step[2], step[1], step[0])
    )
    smooth = ndimage.gaussian_filter(win, 0.7)
    bg = ndimage.grey_opening(smooth, size=size)
    kk, jj, ii = np.meshgrid(
        np.arange(lo_k, hi_k), np.arange(lo_j, hi_j), np.arange(lo_i, hi_i), indexing="ij"
    )
    x = ii.ravel() * step[0]
    y = jj.ravel() * step[1]
    z = kk.ravel() * step[2]
    excess = (win - bg).ravel()
    w = np.clip(excess, 0, None)
    if w.sum() <= 0:
        return None
    c0 = np.array([(w * x).sum(), (w * y).sum(), (w * z).sum()]) / w.sum()
    a0 = float(np.percentile(excess, 99.9))
    # Fit only voxels near the object (the rest of the window carries only noise).
    near = (
        ((x - c0[0]) / (r_guess + 2 * step[0])) ** 2
        + ((y - c0[1]) / (r_guess + 2 * step[1])) ** 2
        + ((z - c0[2]) / (r_guess + 2 * step[2])) ** 2
    ) <= 1.0
    pts = (x[near], y[near], z[near])
    data = excess[near]

    def resid(p: np.ndarray) -> np.ndarray:
        return p[4] * _coverage(pts, p[:3], p[3], step) + p[5] - data

    p0 = np.array([*c0, r_guess, a0, 0.0])
    scale = np.array([1.0, 1.0, 1.0, 1.0, max(a0, 1.0), max(a0, 1.0) * 0.01])
    try:
        sol = optimize.least_squares(
            resid, p0, x_scale=scale, method="trf", diff_step=1e-4, max_nfev=200
        )
    except (ValueError, np.linalg.LinAlgError):
        return None
    p = sol.x
    if not np.all(np.isfinite(p)) or p[3] <= 0 or p[4] <= 0:
        return None
    quality = float(np.sqrt(np.mean(sol.fun**2)) / p[4])
    return p[:3], float(p[3]), float(p[4]), quality


def detect_markers(
    vol: CTVolume,
    *,
    threshold_hu: float = DEFAULT_THRESHOLD_HU,
    require_m2: bool = True,
    n_balls: int = 4,
) -> Detection:
    """Detect marker M's balls and M2 in ``vol``.

    Raises:
        MarkerDetectionError: not exactly ``n_balls`` balls matching marker M, or no single M2
            (with ``require_m2``); the message says what was found.
    """
    step = np.asarray(vol.spacing_mm, dtype=float)
    r_ball = BALL_RADIUS_M * 1e3
    r_m2 = _m2_radius() * 1e3
    mask = vol.hu > threshold_hu
    labels, n = ndimage.label(mask)
    objects: list[DetectedObject] = []
    if n:
        boxes = ndimage.find_objects(labels)
        counts = np.bincount(labels.ravel(), minlength=n + 1) if n < 10000 else None
        for idx, sl in enumerate(boxes, start=1):
            if sl is None:
                continue
            ext = np.array(
                [
                    (sl[2].stop - sl[2].start) * step[0],
                    (sl[1].stop - sl[1].start) * step[1],
                    (sl[0].stop - sl[0].start) * step[2],
                ]
            )
            nvox = int(counts[idx]) if counts is not None else int((labels[sl] == idx).sum())
            centre_idx = np.array(
                [(s.start + s.stop - 1) / 2 for s in (sl[2], sl[1], sl[0])], dtype=float
            )
            rough = vol.index_to_lps(centre_idx)
            size = (float(ext[0]), float(ext[1]), float(ext[2]))
            if np.any(ext > 2 * r_ball * (1 + BALL_RADIUS_RTOL) + 2 * step):
                objects.append(
                    DetectedObject("other", rough, None, None, size, nvox, "too large for a ball")
                )
                continue
            if ext.max() > 3.0 * max(ext.min(), step.max()) + step.max():
                objects.append(DetectedObject("other", rough, None, None, size, nvox, "elongated"))
                continue
            vol_mm3 = nvox * float(np.prod(step))
            r_eq = (3 * vol_mm3 / (4 * np.pi)) ** (1 / 3)
            r_guess = r_ball if abs(r_eq - r_ball) < abs(r_eq - r_m2) else r_m2
            fit = _fit_object(vol, sl, r_guess)
            if fit is None:
                objects.append(DetectedObject("other", rough, None, None, size, nvox, "no fit"))
                continue
            c_grid, r, _a, quality = fit
            c_ct = vol.index_to_lps(c_grid / step)
            if abs(r - r_ball) <= BALL_RADIUS_RTOL * r_ball and quality < 0.25:
                kind, reason = "ball", ""
            elif abs(r - r_m2) <= M2_RADIUS_RTOL * r_m2 and quality < 0.25:
                kind, reason = "m2", ""
            else:
                kind, reason = "other", f"sphere of radius {r:.2f} mm, fit quality {quality:.2f}"
            objects.append(DetectedObject(kind, c_ct, r, quality, size, nvox, reason))
    objects.sort(key=lambda o: (o.kind, -o.n_voxels))
    balls = [o for o in objects if o.kind == "ball"]
    m2s = [o for o in objects if o.kind == "m2"]
    found = [o.to_dict() for o in objects]
    summary = summarize(objects)
    if len(balls) < n_balls:
        raise MarkerDetectionError(
            f"marker M not found: {summary} above {threshold_hu:g} HU; marker M needs "
            f"{n_balls} balls",
            found=found,
        )
    if len(balls) > n_balls:
        balls = _best_subset(balls, n_balls, summary, found)
    if require_m2 and len(m2s) != 1:
        raise MarkerDetectionError(
            f"skin marker M2 not found: {summary} above {threshold_hu:g} HU; exactly one "
            f"ball of {r_m2:g} mm radius is needed",
            found=found,
        )
    return Detection(
        balls_ct_m=np.array([b.centre_ct_m for b in balls]),
        balls=tuple(balls),
        m2=m2s[0] if m2s else None,
        objects=tuple(objects),
        threshold_hu=float(threshold_hu),
    )


def _best_subset(
    balls: list[DetectedObject], n: int, summary: str, found: list[dict[str, Any]]
) -> list[DetectedObject]:
    """The ``n`` balls whose distances match marker M best (when more balls were found)."""
    from ppsr_core.registration import register

    if len(balls) > 8:
        raise MarkerDetectionError(
            f"too many ball-like objects to pick marker M from: {summary}", found=found
        )
    best: tuple[float, list[DetectedObject]] | None = None
    for combo in itertools.combinations(balls, n):
        pts = np.array([b.centre_ct_m for b in combo])
        try:
            reg = register(pts, MARKER_BALLS_M[:n] if n != 4 else None)
        except (RegistrationError, FiducialMatchError):
            continue
        if best is None or reg.fre_mm < best[0]:
            best = (reg.fre_mm, list(combo))
    if best is None:
        raise MarkerDetectionError(
            f"no {n} of the balls found match marker M's distances: {summary}", found=found
        )
    return best[1]
