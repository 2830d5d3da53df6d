"""Recorded breathing traces at the server's edges: build one from a request, summarise it for
the store and the audit log, and list the traces shipped in ``ui_assets/traces/``.

The core (``ppsr_core.physiology.BreathingTrace``) validates a trace; this module only turns
its refusal into an error naming the request field, and keeps the samples out of what is
stored: a stored request holds :func:`trace_summary` (sample count, time span, range and a
sha256 of the samples), never the up to 2 x 200,000 numbers themselves.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "REQUEST_FIELD",
    "load_trace_file",
    "shipped_traces",
    "summary_of",
    "trace_from_arrays",
    "trace_summary",
]

#: Name of the request field that carries a trace.
REQUEST_FIELD = "breathing_trace"


def trace_from_arrays(t_s: Sequence[float], displacement_mm: Sequence[float]) -> Any:
    """``BreathingTrace.from_arrays`` with the refusal naming the request field.

    Args:
        t_s: Sample instants, strictly increasing [s].
        displacement_mm: Skin displacement along the breathing axis at those instants [mm].

    Raises:
        BreathingTraceError: The core refuses the trace; ``details["field"]`` is
            ``"breathing_trace"`` (or ``"breathing_trace.t_s"`` / ``.displacement_mm`` when the
            core names an array; its own name stays in ``details["trace_field"]``) and the
            message starts with ``breathing_trace:``.
    """
    from ppsr_core.errors import BreathingTraceError
    from ppsr_core.physiology import BreathingTrace

    try:
        return BreathingTrace.from_arrays(t_s, displacement_mm)
    except BreathingTraceError as exc:
        inner = exc.details.get("field")
        exc.details["trace_field"] = inner
        exc.details["field"] = (
            f"{REQUEST_FIELD}.{inner}" if inner in ("t_s", "displacement_mm") else REQUEST_FIELD
        )
        if not exc.message.startswith(REQUEST_FIELD):
            exc.message = f"{REQUEST_FIELD}: {exc.message}"
            exc.args = (exc.message,)
        raise


def trace_summary(t_s: Any, displacement_mm: Any) -> dict[str, Any]:
    """What a stored request or an audit entry keeps of a trace.

    Args:
        t_s: (N,) sample instants [s].
        displacement_mm: (N,) displacements [mm].

    Returns:
        ``{"n_samples", "t_start_s", "duration_s", "displacement_min_mm",
        "displacement_max_mm", "sha256"}``; ``sha256`` is over the little-endian float64
        bytes of ``t_s`` followed by those of ``displacement_mm``.
    """
    t = np.ascontiguousarray(np.asarray(t_s, dtype="<f8").reshape(-1))
    d = np.ascontiguousarray(np.asarray(displacement_mm, dtype="<f8").reshape(-1))
    digest = hashlib.sha256()
    digest.update(t.tobytes())
    digest.update(d.tobytes())
    return {
        "n_samples": int(t.size),
        "t_start_s": float(t[0]) if t.size else None,
        "duration_s": float(t[-1] - t[0]) if t.size else None,
        "displacement_min_mm": float(d.min()) if d.size else None,
        "displacement_max_mm": float(d.max()) if d.size else None,
        "sha256": digest.hexdigest(),
    }


def summary_of(trace: Any) -> dict[str, Any]:
    """:func:`trace_summary` of a ``BreathingTrace``."""
    return trace_summary(trace.t_s, trace.displacement_mm)


def load_trace_file(path: Path | str) -> Any:
    """``BreathingTrace.from_csv`` with every refusal one ``InvalidInputError`` naming the file
    (an unreadable file included).

    Raises:
        InvalidInputError: Unreadable file, or the core refuses the trace.
    """
    from ppsr_core.errors import InvalidInputError
    from ppsr_core.physiology import BreathingTrace

    name = Path(path).name
    try:
        return BreathingTrace.from_csv(path)
    except InvalidInputError as exc:
        exc.message = f"trace {name}: {exc.message}"
        exc.args = (exc.message,)
        raise
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"trace {name}: cannot read it ({exc})", path=str(path)) from None


def shipped_traces(folder: Path | None = None) -> list[Path]:
    """The ``*.csv`` traces shipped in ``<assets>/traces/`` (``ppsr_core.assets.traces_dir``),
    sorted by name; empty when the folder is missing."""
    if folder is None:
        from ppsr_core.assets import traces_dir

        folder = traces_dir()
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob("*.csv") if p.is_file())
