"""Uploaded CT series: a zip of DICOM files in, a stored, analysed series out.

The body of ``POST /api/v1/ct-series`` (a zip) is streamed to a temporary file under
``<data_dir>/ct/`` and refused before anything is unpacked when

* it is not a zip, or holds more than :data:`MAX_MEMBERS` entries;
* a member name is absolute, climbs out (``..``), or is a link (path traversal): nothing is
  ever written under a member's name anyway, files are unpacked as ``0000.dcm``, ``0001.dcm``;
* the sizes the zip declares add up to more than ``max_unpacked_bytes``, or a member
  expands more than :data:`MAX_RATIO` times (a zip bomb); while unpacking, the bytes actually
  produced are counted too, so a zip lying about its sizes stops at the limit.

The unpacked files are read (``ppsr_core.ct.dicom.read_series``, ``series_uid`` to pick one
of several) and marker M and M2 detected; a series that cannot be read or has no marker is
refused (422, with what was found) and its files removed. A kept one lives in
``<data_dir>/ct/<id>/`` and in the ``ct_series`` table (schema 2): it survives restarts.
"""

from __future__ import annotations

import shutil
import stat
import tempfile
import uuid
import zipfile
from pathlib import Path, PurePosixPath
from typing import Any

from ppsr_core.errors import CTError, InvalidInputError
from server.store import Store

#: Most entries in an uploaded zip.
MAX_MEMBERS = 5000
#: Largest expansion of one member (uncompressed / compressed size).
MAX_RATIO = 200.0
#: Largest total of unpacked bytes [bytes].
MAX_UNPACKED_BYTES = 2 * 1024**3


class UploadError(InvalidInputError):
    """An upload that is refused before its files are read (not a zip, traversal, bomb)."""

    code = "invalid_upload"


def ct_root(data_dir: Path) -> Path:
    """``<data_dir>/ct``, created if missing."""
    root = Path(data_dir) / "ct"
    root.mkdir(parents=True, exist_ok=True)
    return root


def new_upload_file(data_dir: Path) -> Path:
    """A fresh temporary file under ``<data_dir>/ct/`` for a streamed body."""
    fd, name = tempfile.mkstemp(prefix="upload-", suffix=".zip", dir=ct_root(data_dir))
    import os

    os.close(fd)
    return Path(name)


def _check_member(info: zipfile.ZipInfo) -> None:
    name = info.filename
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or (len(name) > 1 and name[1] == ":"):
        raise UploadError(
            f"zip member {name!r} points outside the upload (absolute path or '..'): refused",
            member=name,
        )
    mode = (info.external_attr >> 16) & 0xFFFF
    if stat.S_ISLNK(mode):
        raise UploadError(f"zip member {name!r} is a symbolic link: refused", member=name)


def unpack_zip(zip_path: Path, dest: Path, *, max_unpacked_bytes: int = MAX_UNPACKED_BYTES) -> int:
    """Unpack the regular files of ``zip_path`` into ``dest`` as ``NNNN.dcm``.

    Returns the number of bytes written. Raises :class:`UploadError` (module docstring).
    """
    try:
        zf = zipfile.ZipFile(zip_path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise UploadError(f"the upload is not a zip file ({exc})") from None
    with zf:
        infos = zf.infolist()
        if len(infos) > MAX_MEMBERS:
            raise UploadError(
                f"the zip holds {len(infos)} entries; at most {MAX_MEMBERS}",
                members=len(infos),
                limit=MAX_MEMBERS,
            )
        declared = 0
        for info in infos:
            _check_member(info)
            if info.is_dir():
                continue
            declared += info.file_size
            ratio = info.file_size / max(info.compress_size, 1)
            if ratio > MAX_RATIO and info.file_size > 1024 * 1024:
                raise UploadError(
                    f"zip member {info.filename!r} expands {ratio:.0f} times (at most "
                    f"{MAX_RATIO:g}): refused as a zip bomb",
                    member=info.filename,
                    ratio=ratio,
                )
        if declared > max_unpacked_bytes:
            raise UploadError(
                f"the zip unpacks to {declared} bytes; at most {max_unpacked_bytes}",
                bytes=declared,
                limit=max_unpacked_bytes,
            )
        dest.mkdir(parents=True, exist_ok=True)
        written = 0
        n = 0
        for info in infos:
            if info.is_dir() or PurePosixPath(info.filename).name.startswith("."):
                continue
            out = dest / f"{n:04d}.dcm"
            n += 1
            try:
                with zf.open(info) as src, open(out, "wb") as dst:
                    while True:
                        chunk = src.read(1 << 20)
                        if not chunk:
                            break
                        written += len(chunk)
                        if written > max_unpacked_bytes:
                            raise UploadError(
                                f"the zip unpacks to more than {max_unpacked_bytes} bytes "
                                "(more than it declares): refused as a zip bomb",
                                limit=max_unpacked_bytes,
                            )
                        dst.write(chunk)
            except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError) as exc:
                raise UploadError(
                    f"zip member {info.filename!r} cannot be unpacked: {exc}"
                ) from None
        return written


def store_series(
    store: Store,
    data_dir: Path,
    zip_path: Path,
    *,
    actor: str,
    series_uid: str | None = None,
    max_unpacked_bytes: int = MAX_UNPACKED_BYTES,
) -> dict[str, Any]:
    """Unpack, read, detect and store one uploaded series. Returns the stored record.

    Raises:
        UploadError, CTError (MarkerDetectionError included): nothing is kept then.
    """
    from ppsr_core.ct.workflow import analyse_series, balls_in_model_order

    series_id = uuid.uuid4().hex
    root = ct_root(data_dir)
    dest = root / series_id
    try:
        nbytes = unpack_zip(zip_path, dest, max_unpacked_bytes=max_unpacked_bytes)
        if not any(dest.iterdir()):
            raise CTError("the zip holds no file")
        scan = analyse_series(dest, series_uid)
        ordered, _ = balls_in_model_order(scan.detection.balls_ct_m)
        detection = scan.detection.report()
        detection["balls_ct_m"] = ordered.tolist()
        detection["m2_ct_m"] = scan.detection.m2_ct_m.tolist()
        record = {
            "id": series_id,
            "series_uid": scan.volume.series_uid,
            "folder": f"ct/{series_id}",
            "n_files": len(scan.volume.meta.get("files", [])),
            "bytes": nbytes,
            "geometry": scan.volume.geometry(),
            "detection": detection,
        }
        return store.create_ct_series(record, actor=actor)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise


def series_folder(data_dir: Path, record: dict[str, Any]) -> Path:
    """The folder of a stored series' files."""
    return Path(data_dir) / record["folder"]
