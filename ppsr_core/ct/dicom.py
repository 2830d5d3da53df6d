"""Read a folder of DICOM CT slices into a volume: HU array + voxel -> LPS affine in metres.

The CT frame is the DICOM patient frame (LPS: +x to the patient's left, +y posterior, +z
superior), in metres like everything else in ppsr. Slices are sorted along the slice normal
(the cross product of the two ImageOrientationPatient directions), never by file name or
InstanceNumber. Every refusal is a :class:`~ppsr_core.errors.CTError` subclass whose message
says what was found.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pydicom
from pydicom.errors import InvalidDicomError
from pydicom.uid import UID

from ppsr_core.errors import (
    CTDuplicateSliceError,
    CTEmptyFolderError,
    CTError,
    CTGantryTiltError,
    CTInconsistentSeriesError,
    CTMissingSliceError,
    CTMultipleSeriesError,
    CTNonUniformSpacingError,
    CTNotCTError,
    CTNotDicomError,
    CTTruncatedFileError,
    CTUnsupportedTransferSyntaxError,
)

__all__ = ["CT_IMAGE_STORAGE", "CTVolume", "SeriesInfo", "list_series", "read_series"]

#: SOP Class UID of (single-frame) CT Image Storage.
CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
#: Relative tolerance on the slice spacing before a series counts as non-uniform.
SPACING_RTOL = 0.01
#: Tolerance on the direction cosines (orientation equal between slices, orthonormal).
ORIENTATION_TOL = 1e-4
#: Most files looked at in one folder (a guard against pointing at a whole disk).
MAX_FILES = 5000


@dataclass(frozen=True)
class SeriesInfo:
    """One series found in a folder (what a refusal lists)."""

    series_uid: str
    modality: str
    description: str
    n_files: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "series_uid": self.series_uid,
            "modality": self.modality,
            "description": self.description,
            "n_files": self.n_files,
        }


@dataclass(frozen=True)
class CTVolume:
    """A CT volume in Hounsfield units on a regular grid in the DICOM patient frame (LPS).

    Attributes:
        hu: Hounsfield units, shape (n_slices, rows, columns), float32, indexed ``[k, j, i]``
            (k along the slice normal, j down the rows, i along a row).
        affine: Voxel index (i, j, k, 1) -> LPS point [m], shape (4, 4).
        spacing_mm: Voxel size (column step, row step, slice step) [mm].
        series_uid: SeriesInstanceUID.
        description: SeriesDescription (may be empty).
        meta: A few attributes of the first slice (patient id, study uid, kVp, ...).
    """

    hu: np.ndarray
    affine: np.ndarray
    spacing_mm: tuple[float, float, float]
    series_uid: str
    description: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(n_slices, rows, columns)."""
        return (int(self.hu.shape[0]), int(self.hu.shape[1]), int(self.hu.shape[2]))

    @property
    def rotation(self) -> np.ndarray:
        """Unit grid directions (row direction, column direction, slice normal) as columns."""
        return self.affine[:3, :3] / (np.asarray(self.spacing_mm) * 1e-3)

    def index_to_lps(self, ijk: np.ndarray) -> np.ndarray:
        """Continuous voxel indices (i, j, k), shape (..., 3) -> LPS points [m]."""
        ijk = np.asarray(ijk, dtype=np.float64)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def lps_to_index(self, p_m: np.ndarray) -> np.ndarray:
        """LPS points [m], shape (..., 3) -> continuous voxel indices (i, j, k)."""
        p = np.asarray(p_m, dtype=np.float64) - self.affine[:3, 3]
        return np.linalg.solve(self.affine[:3, :3], p.reshape(-1, 3).T).T.reshape(p.shape)

    def geometry(self) -> dict[str, Any]:
        """JSON-ready geometry: shape, spacing, origin, directions, affine, extent."""
        corners = np.array(
            [
                [i, j, k]
                for i in (0, self.shape[2] - 1)
                for j in (0, self.shape[1] - 1)
                for k in (0, self.shape[0] - 1)
            ],
            dtype=float,
        )
        pts = self.index_to_lps(corners)
        return {
            "frame": "LPS",
            "series_uid": self.series_uid,
            "description": self.description,
            "n_slices": self.shape[0],
            "rows": self.shape[1],
            "columns": self.shape[2],
            "voxel_mm": list(self.spacing_mm),
            "origin_m": self.affine[:3, 3].tolist(),
            "row_direction": self.rotation[:, 0].tolist(),
            "column_direction": self.rotation[:, 1].tolist(),
            "slice_normal": self.rotation[:, 2].tolist(),
            "affine_m": self.affine.tolist(),
            "bounds_m": [pts.min(axis=0).tolist(), pts.max(axis=0).tolist()],
            "hu_range": [float(self.hu.min()), float(self.hu.max())],
        }


@dataclass
class _Header:
    path: Path
    ds: Any


def _files(folder: Path) -> list[Path]:
    if not folder.exists():
        raise CTEmptyFolderError(f"{folder} does not exist", folder=str(folder))
    if folder.is_file():
        raise CTEmptyFolderError(
            f"{folder} is a file; give the folder that holds the series", folder=str(folder)
        )
    out: list[Path] = []
    for root, dirs, names in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(names):
            if name.startswith(".") or name.upper() == "DICOMDIR":
                continue
            out.append(Path(root) / name)
            if len(out) > MAX_FILES:
                raise CTError(
                    f"{folder} holds more than {MAX_FILES} files; give the folder of one series",
                    folder=str(folder),
                    limit=MAX_FILES,
                )
    if not out:
        raise CTEmptyFolderError(f"{folder} holds no file", folder=str(folder))
    return out


def _headers(folder: Path) -> tuple[list[_Header], int]:
    """Parse every file's header (no pixels). Returns the DICOM ones and the non-DICOM count."""
    paths = _files(folder)
    headers: list[_Header] = []
    skipped = 0
    for p in paths:
        try:
            ds = pydicom.dcmread(p, stop_before_pixels=True)
        except InvalidDicomError:
            skipped += 1
            continue
        except Exception as exc:  # pydicom raises many types on a damaged file
            raise CTTruncatedFileError(
                f"{p.name} cannot be parsed as DICOM ({type(exc).__name__}: {exc}); "
                "truncated or damaged file?",
                file=p.name,
            ) from None
        if "SOPClassUID" not in ds and "SeriesInstanceUID" not in ds:
            skipped += 1
            continue
        headers.append(_Header(p, ds))
    if not headers:
        raise CTNotDicomError(
            f"no DICOM file among the {len(paths)} file(s) of {folder}",
            folder=str(folder),
            files=len(paths),
        )
    return headers, skipped


def _series_of(headers: Iterable[_Header]) -> dict[str, list[_Header]]:
    groups: dict[str, list[_Header]] = {}
    for h in headers:
        groups.setdefault(str(h.ds.get("SeriesInstanceUID", "")), []).append(h)
    return groups


def list_series(folder: str | os.PathLike[str]) -> list[SeriesInfo]:
    """The series of a folder (uid, modality, description, number of files)."""
    headers, _ = _headers(Path(folder))
    return [_info(uid, hs) for uid, hs in _series_of(headers).items()]


def _info(uid: str, hs: list[_Header]) -> SeriesInfo:
    ds = hs[0].ds
    return SeriesInfo(
        series_uid=uid,
        modality=str(ds.get("Modality", "")),
        description=str(ds.get("SeriesDescription", "")),
        n_files=len(hs),
    )


def _vec(ds: Any, name: str, n: int, where: str) -> np.ndarray:
    value = ds.get(name)
    if value is None:
        raise CTInconsistentSeriesError(
            f"{where} has no {name}: the slice geometry is unknown", file=where, attribute=name
        )
    try:
        a = np.array([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        raise CTInconsistentSeriesError(
            f"{where}: {name} is not {n} numbers", file=where, attribute=name
        ) from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise CTInconsistentSeriesError(
            f"{where}: {name} must hold {n} finite numbers, got {list(value)}",
            file=where,
            attribute=name,
        )
    return a


def _check_ct(uid: str, hs: list[_Header]) -> None:
    for h in hs:
        ds = h.ds
        modality = str(ds.get("Modality", ""))
        sop = str(ds.get("SOPClassUID", ""))
        if modality != "CT" or sop != CT_IMAGE_STORAGE:
            sop_name = UID(sop).name if sop else "no SOP class"
            raise CTNotCTError(
                f"{h.path.name} is not a CT image (Modality {modality or 'missing'}, "
                f"SOP class {sop_name}); only single-frame CT Image Storage is read",
                file=h.path.name,
                modality=modality,
                sop_class_uid=sop,
                series_uid=uid,
            )
        ts = ds.file_meta.get("TransferSyntaxUID") if hasattr(ds, "file_meta") else None
        if ts is not None and UID(str(ts)).is_compressed:
            raise CTUnsupportedTransferSyntaxError(
                f"{h.path.name} uses the compressed transfer syntax {UID(str(ts)).name} "
                f"({ts}), which this reader does not decode; export the series uncompressed "
                "(Explicit or Implicit VR Little Endian)",
                file=h.path.name,
                transfer_syntax_uid=str(ts),
                transfer_syntax=UID(str(ts)).name,
            )


def read_series(folder: str | os.PathLike[str], series_uid: str | None = None) -> CTVolume:
    """Read one CT series of a folder (sub-folders included) into a :class:`CTVolume`.

    Args:
        folder: The folder of DICOM files.
        series_uid: The SeriesInstanceUID to read when the folder holds several series.

    Raises:
        CTError: one of its subclasses for an empty folder, no DICOM file, several series
            (listed) and none picked, not CT, compressed transfer syntax, truncated file,
            inconsistent slices, duplicate or missing slices, non-uniform spacing, gantry tilt.
    """
    folder = Path(folder)
    headers, skipped = _headers(folder)
    groups = _series_of(headers)
    if series_uid is not None:
        if series_uid not in groups:
            raise CTMultipleSeriesError(
                f"series {series_uid} is not in {folder}; it holds "
                + "; ".join(_describe(_info(u, hs)) for u, hs in groups.items()),
                series=[_info(u, hs).to_dict() for u, hs in groups.items()],
            )
        uid = series_uid
    elif len(groups) > 1:
        infos = [_info(u, hs) for u, hs in groups.items()]
        raise CTMultipleSeriesError(
            f"{folder} holds {len(groups)} series; pick one with series_uid (--series-uid): "
            + "; ".join(_describe(i) for i in infos),
            series=[i.to_dict() for i in infos],
        )
    else:
        uid = next(iter(groups))
    hs = groups[uid]
    _check_ct(uid, hs)
    return _assemble(uid, hs, skipped)


def _describe(info: SeriesInfo) -> str:
    desc = f" '{info.description}'" if info.description else ""
    return f"{info.series_uid} ({info.modality}{desc}, {info.n_files} files)"


def _assemble(uid: str, hs: list[_Header], skipped: int) -> CTVolume:
    first = hs[0]
    iop0 = _vec(first.ds, "ImageOrientationPatient", 6, first.path.name)
    ps0 = _vec(first.ds, "PixelSpacing", 2, first.path.name)
    rows0, cols0 = int(first.ds.get("Rows", 0)), int(first.ds.get("Columns", 0))
    fmt0 = _pixel_format(first)
    row_dir, col_dir = iop0[:3], iop0[3:]
    if (
        abs(np.linalg.norm(row_dir) - 1) > 1e-3
        or abs(np.linalg.norm(col_dir) - 1) > 1e-3
        or abs(row_dir @ col_dir) > 1e-3
    ):
        raise CTInconsistentSeriesError(
            f"{first.path.name}: ImageOrientationPatient {iop0.tolist()} is not two orthogonal "
            "unit vectors",
            file=first.path.name,
        )
    if rows0 < 1 or cols0 < 1 or np.any(ps0 <= 0):
        raise CTInconsistentSeriesError(
            f"{first.path.name}: Rows {rows0}, Columns {cols0}, PixelSpacing {ps0.tolist()} "
            "must be positive",
            file=first.path.name,
        )
    row_dir = row_dir / np.linalg.norm(row_dir)
    col_dir = col_dir - (col_dir @ row_dir) * row_dir
    col_dir /= np.linalg.norm(col_dir)
    normal = np.cross(row_dir, col_dir)

    positions = []
    sop_seen: dict[str, str] = {}
    for h in hs:
        name = h.path.name
        iop = _vec(h.ds, "ImageOrientationPatient", 6, name)
        ps = _vec(h.ds, "PixelSpacing", 2, name)
        rows, cols = int(h.ds.get("Rows", 0)), int(h.ds.get("Columns", 0))
        if (rows, cols) != (rows0, cols0):
            raise CTInconsistentSeriesError(
                f"{name} is {rows} x {cols} pixels, {first.path.name} {rows0} x {cols0}: "
                "one series must have one image size",
                file=name,
                rows=rows,
                columns=cols,
            )
        if np.max(np.abs(ps - ps0)) > 1e-4:
            raise CTInconsistentSeriesError(
                f"{name} has PixelSpacing {ps.tolist()} mm, {first.path.name} {ps0.tolist()} mm",
                file=name,
            )
        if np.max(np.abs(iop - iop0)) > ORIENTATION_TOL:
            raise CTInconsistentSeriesError(
                f"{name} has ImageOrientationPatient {iop.tolist()}, {first.path.name} "
                f"{iop0.tolist()}: one series must have one orientation",
                file=name,
            )
        if _pixel_format(h) != fmt0:
            raise CTInconsistentSeriesError(
                f"{name} stores its pixels as {_pixel_format(h)}, {first.path.name} as {fmt0}",
                file=name,
            )
        sop = str(h.ds.get("SOPInstanceUID", ""))
        if sop and sop in sop_seen:
            raise CTDuplicateSliceError(
                f"{name} and {sop_seen[sop]} are the same slice (SOPInstanceUID {sop})",
                files=[sop_seen[sop], name],
            )
        sop_seen[sop] = name
        positions.append(_vec(h.ds, "ImagePositionPatient", 3, name))
    if len(hs) < 2:
        raise CTMissingSliceError(
            f"series {uid} has a single slice; a volume needs at least 2", n_slices=len(hs)
        )
    pos = np.array(positions)
    along = pos @ normal
    order = np.argsort(along, kind="stable")
    hs = [hs[i] for i in order]
    pos, along = pos[order], along[order]
    steps = np.diff(along)
    spacing = float(np.median(steps))
    for k, s in enumerate(steps):
        if s < max(1e-3, 0.01 * spacing):
            raise CTDuplicateSliceError(
                f"{hs[k].path.name} and {hs[k + 1].path.name} lie at the same position along "
                f"the slice normal ({along[k]:.3f} mm)",
                files=[hs[k].path.name, hs[k + 1].path.name],
                position_mm=float(along[k]),
            )
    # Gantry tilt: the slice origins must advance along the normal, not sideways.
    sideways = pos - pos[0] - np.outer(along - along[0], normal)
    shear = float(np.max(np.linalg.norm(sideways, axis=1)))
    if shear > max(0.01, 0.01 * spacing):
        tilt = float(np.degrees(np.arctan2(shear, along[-1] - along[0])))
        raise CTGantryTiltError(
            f"the slice positions move {shear:.2f} mm sideways over the series (a gantry tilt "
            f"of about {tilt:.1f} deg, or sheared geometry); this reader needs slices stacked "
            "along their normal: reconstruct without tilt",
            shear_mm=shear,
            tilt_deg=tilt,
        )
    bad = np.flatnonzero(np.abs(steps - spacing) > SPACING_RTOL * spacing)
    if bad.size:
        k = int(bad[0])
        ratio = steps[k] / spacing
        if abs(ratio - round(ratio)) < 0.05 and round(ratio) >= 2:
            raise CTMissingSliceError(
                f"{int(round(ratio)) - 1} slice(s) missing between {hs[k].path.name} "
                f"({along[k]:.2f} mm) and {hs[k + 1].path.name} ({along[k + 1]:.2f} mm): the "
                f"gap is {steps[k]:.2f} mm, the slice spacing {spacing:.2f} mm",
                files=[hs[k].path.name, hs[k + 1].path.name],
                gap_mm=float(steps[k]),
                spacing_mm=spacing,
            )
        raise CTNonUniformSpacingError(
            f"the slice spacing varies from {steps.min():.3f} to {steps.max():.3f} mm (first "
            f"off between {hs[k].path.name} and {hs[k + 1].path.name}); resample the series to "
            "a uniform spacing",
            min_mm=float(steps.min()),
            max_mm=float(steps.max()),
        )

    hu = np.empty((len(hs), rows0, cols0), dtype=np.float32)
    for k, h in enumerate(hs):
        hu[k] = _read_pixels(h, rows0, cols0, fmt0)
    dc, dr = float(ps0[1]), float(ps0[0])  # PixelSpacing = (row step, column step)
    affine = np.eye(4)
    affine[:3, 0] = row_dir * dc * 1e-3
    affine[:3, 1] = col_dir * dr * 1e-3
    affine[:3, 2] = normal * spacing * 1e-3
    affine[:3, 3] = pos[0] * 1e-3
    ds0 = hs[0].ds
    meta = {
        "patient_id": str(ds0.get("PatientID", "")),
        "study_uid": str(ds0.get("StudyInstanceUID", "")),
        "kvp": float(ds0.KVP) if "KVP" in ds0 and ds0.KVP not in (None, "") else None,
        "skipped_files": skipped,
        "files": [h.path.name for h in hs],
    }
    return CTVolume(
        hu=hu,
        affine=affine,
        spacing_mm=(dc, dr, spacing),
        series_uid=uid,
        description=str(ds0.get("SeriesDescription", "")),
        meta=meta,
    )


def _pixel_format(h: _Header) -> tuple[int, int, int, str]:
    ds = h.ds
    fmt = (
        int(ds.get("BitsAllocated", 0)),
        int(ds.get("PixelRepresentation", 0)),
        int(ds.get("SamplesPerPixel", 1)),
        str(ds.file_meta.get("TransferSyntaxUID", "")) if hasattr(ds, "file_meta") else "",
    )
    if fmt[0] not in (8, 16, 32) or fmt[2] != 1:
        raise CTInconsistentSeriesError(
            f"{h.path.name}: {fmt[0]} bits allocated, {fmt[2]} samples per pixel; a CT slice "
            "has 1 sample of 8, 16 or 32 bits",
            file=h.path.name,
        )
    return fmt


def _read_pixels(h: _Header, rows: int, cols: int, fmt: tuple[int, int, int, str]) -> np.ndarray:
    bits, signed, _, ts = fmt
    try:
        ds = pydicom.dcmread(h.path)
        data = ds.PixelData
    except Exception as exc:  # damaged after the header, or no pixel data at all
        raise CTTruncatedFileError(
            f"{h.path.name}: its pixel data cannot be read ({type(exc).__name__}); truncated file?",
            file=h.path.name,
        ) from None
    n = rows * cols * (bits // 8)
    if len(data) < n:
        raise CTTruncatedFileError(
            f"{h.path.name} is truncated: {len(data)} bytes of pixel data, {rows} x {cols} x "
            f"{bits // 8} = {n} expected",
            file=h.path.name,
            bytes=len(data),
            expected=n,
        )
    big = ts == "1.2.840.10008.1.2.2"
    dtype = np.dtype(f"{'>' if big else '<'}{'i' if signed else 'u'}{bits // 8}")
    px = np.frombuffer(data, dtype=dtype, count=rows * cols).reshape(rows, cols)
    slope = float(ds.get("RescaleSlope", 1.0) or 1.0)
    intercept = float(ds.get("RescaleIntercept", 0.0) or 0.0)
    return px.astype(np.float32) * np.float32(slope) + np.float32(intercept)
