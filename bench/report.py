"""Render ``bench/results/latest.json`` as the README's results table (Markdown).

Usage: ``python -m bench.report [PATH]`` prints the table; the README section "Results" is
pasted from it after every ``make bench``, so the README never shows a figure that was not
measured.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from bench.run import RESULTS


def _f(value: Any, fmt: str) -> str:
    if value is None:
        return "n/a"
    try:
        return fmt.format(value)
    except (TypeError, ValueError):
        return str(value)


def _part(srv: dict[str, Any], key: str) -> dict[str, Any]:
    d = srv.get(key) or {}
    return {} if "error" in d else d


def rows(d: dict[str, Any]) -> list[tuple[str, str, str]]:
    """(figure, measured, target) rows from a ``make bench`` result."""
    p, s = d["paper"], d["speed"]
    out = [
        (
            "paper, 20 iterations: tip error max, last iteration",
            _f(p["tip_error_max_mm_last"], "{:.2e} mm"),
            "<= 0.05 mm (aim 0.01)",
        ),
        (
            "paper, 20 iterations: actuator error max, last iteration",
            _f(p["actuator_error_max_mm_last"], "{:.2e} mm"),
            "<= 0.05 mm (aim 0.01)",
        ),
        ("paper: tip error fall, iteration 1 -> 20", _f(p["tip_fall"], "{:.0f}x"), ">= 10x"),
        (
            "paper: tip to focus at the end of insertion (regular; default = adaptive synchronizer,"
            " fixed below)",
            _f(p["tip_to_focus_mm_regular"], "{:.2e} mm"),
            "",
        ),
        (
            "speed: ilc_wall_s / bare_wall_s (160,000 steps)",
            f"{_f(s['ilc_wall_s'], '{:.2f}')} / {_f(s['bare_wall_s'], '{:.2f}')} s",
            "",
        ),
        ("speed: ratio (wall; CPU)", f"{s['ratio']:.2f}; {s['ratio_cpu']:.2f}", "<= 1.5"),
        (
            "speed: pin_step_us vs rtb_step_us (roboticstoolbox-python)",
            f"{_f(s['pin_step_us'], '{:.1f}')} vs {_f(s['rtb_step_us'], '{:.0f}')} us",
            "",
        ),
    ]
    from bench.run import _api_route

    srv = d.get("server") or {}
    api, ab = _part(srv, "api_latency"), _part(srv, "abort_latency")
    vc, ld = _part(srv, "viewer_cpu"), _part(srv, "load")
    if srv:
        out += [
            (
                "POST /plans (paper) p50 / p99",
                f"{_f(api.get('p50_ms'), '{:.0f}')} / {_f(api.get('p99_ms'), '{:.0f}')} ms",
                "",
            ),
            (
                f"abort -> first retracting frame, p50 / p99 over {ab.get('aborts', 'n/a')}"
                + (" (operator process)" if ab.get("via") == "operator" else ""),
                f"{_f(ab.get('p50_ms'), '{:.1f}')} / {_f(ab.get('p99_ms'), '{:.1f}')} ms",
                "p99 <= 10 ms",
            ),
            (
                "the same on the REST API's port, alternating with it in that run",
                _api_route(ab),
                "",
            ),
            (
                "viewer CPU at 30 Hz, one browser",
                _f(vc.get("cpu_percent_one_core"), "{:.1f} % of a core"),
                "<= 25 %",
            ),
        ]
        if ld:
            lat = ld.get("latency_ms") or {}
            streams = ld.get("streams") or []
            aborts = ld.get("abort_to_retracting_ms") or []
            out.append(
                (
                    f"load: {ld.get('rest_clients')} REST clients + {ld.get('stream_clients')} "
                    "streams"
                    + (
                        " (+ the timed one, on the operator's port)"
                        if ld.get("aborts_via") == "operator"
                        else ""
                    )
                    + f", {_f(ld.get('duration_s'), '{:.0f}')} s",
                    f"{ld.get('requests')} requests ({_f(ld.get('requests_per_s'), '{:.0f}')}/s), "
                    f"{ld.get('errors')} errors; latency p50 {_f(lat.get('p50'), '{:.0f}')} / "
                    f"p99 {_f(lat.get('p99'), '{:.0f}')} ms; streams "
                    + " and ".join(f"{st['frames_per_s']:.1f}" for st in streams)
                    + " frames/s"
                    + (f"; abort under load {max(aborts):.0f} ms" if aborts else ""),
                    "0 errors, streams >= 30 /s",
                )
            )
        from bench.run import (
            _abort_parts,
            _abort_split,
            _aborts,
            _late,
            _late_where,
            _pace,
            _priority,
        )

        sat = _part(srv, "saturated")
        out += [
            ("load: abort -> first retracting frame, p99", _aborts(ld, "p99"), "<= 20 ms"),
            (
                "load: the aborts' parts, p50 / p99: client -> handler ; server ; -> client",
                _abort_parts(ld),
                "",
            ),
            (
                "load: the slowest abort, client -> handler / server / -> client",
                _abort_split(ld),
                "",
            ),
            ("load: 1 kHz control steps in late ticks", _late(ld), "<= 0.1 %"),
            ("load: where the late ticks' time went (ms)", _late_where(ld), ""),
            (
                "saturated (2 CPU hogs, 4 clients building plans): abort -> retracting p50 / max",
                _aborts(sat, "p50", "max"),
                "<= 20 ms",
            ),
            ("saturated: puncture pace (simulated s per wall s)", _pace(sat), ">= 0.98"),
            ("saturated: 1 kHz control steps in late ticks", _late(sat), ""),
            ("load / saturated: supervised runs, and why any faulted", _runs(ld, sat), ""),
            (
                "load / saturated: CPU the hypervisor took from this machine (steal, both CPUs)",
                f"{_f(ld.get('machine_steal_cores'), '{:.3f}')} / "
                f"{_f(sat.get('machine_steal_cores'), '{:.3f}')} cores",
                "",
            ),
            (
                "load / saturated: dashboard frames a browser got (none between runs)",
                _dashboard(ld, sat),
                "",
            ),
            ("controller process priority", _priority(ld), ""),
        ]
    return out


def _dashboard(*parts: dict[str, Any]) -> str:
    """Frames per second the load runs' browser got from the dashboard (``bench.load``)."""
    out = []
    for d in parts:
        got = d.get("dashboard") or {}
        rate = got.get("frames_per_s")
        out.append("n/a" if rate is None else f"{rate:.1f} /s")
    return " / ".join(out)


def _runs(*parts: dict[str, Any]) -> str:
    out = []
    for d in parts:
        runs = d.get("supervised_runs") or {}
        text = ", ".join(f"{n} {k}" for k, n in sorted(runs.items())) or "n/a"
        reasons = sorted(set(d.get("fault_reasons") or []))
        out.append(text + (f" ({'; '.join(reasons)})" if reasons else ""))
    return " / ".join(out)


def breathing_rows(d: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """(figure, fixed, adaptive, target) rows of issue 9 (``bench.breathing``)."""
    from bench.breathing import rows as _rows

    return _rows(d.get("breathing") or {"error": "not measured"})


def markdown(d: dict[str, Any]) -> str:
    """The README's results: the main table, then fixed vs adaptive side by side (issue 9)."""
    lines = ["| figure | measured | target |", "| --- | --- | --- |"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows(d)]
    lines += [
        "",
        "Fixed-timer (the paper's) vs adaptive synchronizer on the same patients; a figure that "
        "misses its must-reach target is marked FALLS SHORT.",
        "",
        "| figure | fixed | adaptive | target |",
        "| --- | --- | --- | --- |",
    ]
    lines += [f"| {a} | {b} | {c} | {t} |" for a, b, c, t in breathing_rows(d)]
    from bench.run import SECTIONS, section_rows

    for key, (_, title) in SECTIONS.items():
        if key not in d:
            continue
        lines += ["", f"{title}:", "", "| figure | measured | target |", "| --- | --- | --- |"]
        lines += [f"| {a} | {b} | {c} |" for a, b, c in section_rows(key, d[key])]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    path = Path(args[0]) if args else RESULTS / "latest.json"
    print(markdown(json.loads(path.read_text(encoding="utf-8"))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
