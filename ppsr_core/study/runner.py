"""Run a study into a folder: ``spec.json``, ``status.json`` (atomic), ``results.csv`` (rows
appended as patients finish), then ``results.parquet``, ``summary.json`` and ``figures/``.

``--resume`` reads the rows already in ``results.csv`` and runs only the patients that are not
complete; a folder holding another study, or rows without ``resume``, is refused before
anything runs. ``python -m ppsr_core.study.runner DIR`` runs (or resumes) the study whose
``spec.json`` and ``run.json`` (backend, workers) are in DIR: the REST API's runner process;
SIGTERM / SIGINT cancel it cleanly.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ppsr_core.errors import InvalidInputError, PPSRError
from ppsr_core.study import results
from ppsr_core.study.backends import BACKENDS, EventCallback, run_local, run_ray
from ppsr_core.study.spec import StudySpec, parse_spec, patient_tasks

#: Study states in ``status.json``.
STATES: tuple[str, ...] = ("queued", "running", "done", "cancelled", "failed", "interrupted")
TERMINAL_STATES: tuple[str, ...] = ("done", "cancelled", "failed", "interrupted")
MAX_WORKERS: int = 256


@dataclass
class Progress:
    """What ``on_progress`` gets after each patient (and once at the start)."""

    patients_total: int
    patients_done: int
    rows_total: int
    rows_done: int
    failed_rows: int
    elapsed_s: float
    resumed_patients: int = 0
    last_rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def rate_patients_per_min(self) -> float | None:
        """Patients run in this session per minute."""
        n = self.patients_done - self.resumed_patients
        return 60.0 * n / self.elapsed_s if n > 0 and self.elapsed_s > 0 else None

    @property
    def eta_s(self) -> float | None:
        """Time left at the current rate [s]."""
        rate = self.rate_patients_per_min
        left = self.patients_total - self.patients_done
        return 60.0 * left / rate if rate else None

    def to_dict(self) -> dict[str, Any]:
        """For ``status.json``."""
        return {
            "patients_total": self.patients_total,
            "patients_done": self.patients_done,
            "rows_total": self.rows_total,
            "rows_done": self.rows_done,
            "failed_rows": self.failed_rows,
            "elapsed_s": self.elapsed_s,
            "rate_patients_per_min": self.rate_patients_per_min,
            "eta_s": self.eta_s,
        }


def load_spec_file(path: str | Path) -> StudySpec:
    """Read and validate a spec file (a trace folder is relative to the file)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InvalidInputError(f"no such spec file: {path}", field="spec") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"cannot read {path}: {exc}", field="spec") from None
    except json.JSONDecodeError as exc:
        raise InvalidInputError(
            f"{path} is not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})",
            field="spec",
        ) from None
    return parse_spec(data, base_dir=p.parent)


def check_run_options(backend: str, workers: int) -> None:
    """Refuse an unknown backend or a worker count out of range."""
    if backend not in BACKENDS:
        raise InvalidInputError(
            f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}", field="backend"
        )
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= MAX_WORKERS:
        raise InvalidInputError(
            f"workers must be an integer in [1, {MAX_WORKERS}], got {workers!r}", field="workers"
        )


def write_status(out_dir: str | Path, **status: Any) -> None:
    """``status.json``, atomically, with ``updated_at``."""
    status["updated_at"] = time.time()
    results.write_json(Path(out_dir) / "status.json", status)


def read_status(out_dir: str | Path) -> dict[str, Any] | None:
    """``status.json`` or None."""
    try:
        data = json.loads((Path(out_dir) / "status.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def prepare(spec: StudySpec, out_dir: str | Path, resume: bool) -> list[dict[str, Any]]:
    """Create the folder and ``spec.json``; the rows already there (``resume``).

    Raises:
        InvalidInputError: The folder holds another study, or rows and not ``resume``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spec_path = out / "spec.json"
    normalised = spec.to_dict()
    if spec_path.exists():
        try:
            old = json.loads(spec_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            old = None
        if old != normalised:
            raise InvalidInputError(
                f"{out} holds another study (its spec.json differs): choose another --out",
                field="out",
            )
    rows = results.read_rows(out)
    if rows and not resume:
        raise InvalidInputError(
            f"{out} already holds {len(rows)} result rows: --resume to continue, or another --out",
            field="out",
        )
    results.write_json(spec_path, normalised)
    return rows


def run_study(
    spec: StudySpec,
    out_dir: str | Path,
    *,
    backend: str = "local",
    workers: int = 1,
    resume: bool = False,
    cancel: threading.Event | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    on_event: EventCallback | None = None,
    ray_address: str | None = None,
    figures: bool = True,
) -> dict[str, Any]:
    """Run (or resume) ``spec`` into ``out_dir`` (module docstring).

    Returns:
        ``{"state": "done" | "cancelled", "summary": ..., "progress": ..., "files": [...]}``.
    """
    check_run_options(backend, workers)
    out = Path(out_dir)
    existing = prepare(spec, out, resume)
    cancel = cancel or threading.Event()
    tasks = patient_tasks(spec)
    have = {results.row_key(r) for r in existing}
    per_patient = spec.punctures * len(spec.synchronizers)
    done_patients = {
        t.patient
        for t in tasks
        if all((t.patient, k, s) in have for k in range(spec.punctures) for s in spec.synchronizers)
    }
    pending = [t for t in tasks if t.patient not in done_patients]
    kept = [r for r in existing if r["patient"] in done_patients]
    t0 = time.perf_counter()
    started_at = time.time()
    progress = Progress(
        patients_total=spec.patients,
        patients_done=len(done_patients),
        rows_total=spec.rows,
        rows_done=len(done_patients) * per_patient,
        failed_rows=sum(1 for r in kept if r["outcome"] == "failed"),
        elapsed_s=0.0,
        resumed_patients=len(done_patients),
    )
    common = {"backend": backend, "workers": workers, "pid": os.getpid(), "started_at": started_at}
    write_status(out, state="running", **common, **progress.to_dict())
    if on_progress:
        on_progress(progress)
    writer = results.ResultsWriter(out)
    lock = threading.Lock()

    def on_rows(task: Any, rows: list[dict[str, Any]]) -> None:
        with lock:
            writer.write(rows)
            progress.patients_done += 1
            progress.rows_done += len(rows)
            progress.failed_rows += sum(1 for r in rows if r.get("outcome") == "failed")
            progress.elapsed_s = time.perf_counter() - t0
            progress.last_rows = rows
            write_status(out, state="running", **common, **progress.to_dict())
            if on_progress:
                on_progress(progress)

    state = "failed"
    try:
        if backend == "local":
            finished = run_local(pending, workers, on_rows, cancel=cancel, on_event=on_event)
        else:
            finished = run_ray(pending, workers, on_rows, cancel=cancel, address=ray_address)
        state = "done" if finished else "cancelled"
    except KeyboardInterrupt:
        state = "cancelled"
    finally:
        writer.close()
        progress.elapsed_s = time.perf_counter() - t0
        rows = results.read_rows(out)
        files = _finish(spec, out, rows, figures)
        write_status(out, state=state, **common, **progress.to_dict(), files=files)
    return {
        "state": state,
        "summary": json.loads((out / "summary.json").read_text(encoding="utf-8")),
        "progress": progress.to_dict(),
        "files": files,
    }


def _finish(spec: StudySpec, out: Path, rows: list[dict[str, Any]], figures: bool) -> list[str]:
    """Parquet, summary and figures from every row written so far; the files made."""
    files = ["spec.json", "results.csv"]
    results.write_parquet(out, rows)
    files.append("results.parquet")
    summary = results.summarise(rows, spec.synchronizers)
    summary["complete"] = len(rows) == spec.rows
    summary["rows_expected"] = spec.rows
    summary["spec"] = spec.to_dict()
    results.write_json(out / "summary.json", summary)
    files.append("summary.json")
    if figures and rows:
        from ppsr_core.study.figures import study_figures

        for path in study_figures(rows, spec, out / "figures"):
            files.append(f"figures/{path.name}")
    return files


def _main(argv: list[str]) -> int:
    """The REST runner's entry: ``python -m ppsr_core.study.runner DIR``."""
    out = Path(argv[0])
    cancel = threading.Event()

    def stop(signum: int, frame: Any) -> None:
        cancel.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        opts = json.loads((out / "run.json").read_text(encoding="utf-8"))
        spec = parse_spec(json.loads((out / "spec.json").read_text(encoding="utf-8")))
        run_study(
            spec,
            out,
            backend=str(opts.get("backend", "local")),
            workers=int(opts.get("workers", 1)),
            resume=True,
            cancel=cancel,
            ray_address=opts.get("ray_address"),
        )
    except PPSRError as exc:
        write_status(out, state="failed", error=exc.to_dict())
        return 2
    except Exception as exc:  # noqa: BLE001 - said in status.json, never lost
        write_status(
            out,
            state="failed",
            error={"code": "internal_error", "message": f"{type(exc).__name__}: {exc}"},
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
