"""Load on the real server (issue 6 §2): 20 REST clients polling and creating plans, plus 2
supervision-stream clients, for ``duration_s`` seconds on loopback.

What runs: ``ppsr serve`` in its own process (viewer on, as users run it) on a temporary data
dir, and, in this process, one asyncio loop with (except the operator, below)

* 20 REST clients, each its own keep-alive connection, each looping: a request, then
  ``think_s`` of think time (a dashboard polling). The mix, drawn per request from a seeded
  generator: ``GET /supervision`` (the rest), 20 % ``GET /plans?limit=10``, 15 %
  ``GET /audit?limit=20``, 10 % ``GET /plans/{id}`` (a plan created earlier), 10 %
  ``GET /supervision/gains``, ``plan_fraction`` (2.5 %) ``POST /plans`` (a short clinical
  plan: IK, splines, feasibility and a store write, ~0.17 s of CPU in the server process on
  every request: the dominant load; 5 % halves the puncture's pace on 2 loaded cores);
* 2 websocket clients on ``/api/v1/supervision/stream``, stamping every frame on arrival;
* one operator that keeps a supervised run going at speed 1 (start, wait for its end, start
  again), so the streams carry a live puncture (~100 Hz) as well as learning/idle (~33 Hz).
  The operator and the first stream client, whose frames time its aborts, run in a process of
  their own (``_operator_main``): on the loop of the 20 REST clients a frame waited up to
  42 ms for its stamp, a delay of the measuring client, not of the server.

An error is any response with an unexpected status, any exception or timeout, a stream that
ends early, or a ``Traceback`` / ``ERROR`` line in the server's stderr. Latencies are what the
clients see (request sent -> response read), their own event loop included.

Run: ``python -m bench.load [--duration 30]`` (prints JSON) or ``bench.load.run(duration_s=30)``
(``make bench``). ``tests/reliability/test_load.py`` runs an 8 s version.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench._abort import AsyncAbortClient
from bench._serve import SHORT_PLAN, ServeProcess, kept_off, raise_client_priority
from bench.abort_latency import stage_summary, stages_from
from bench.viewer_cpu import browser_rates, start_browser

_TOKEN = "bench-load-operator-token-0123456"
REST_CLIENTS = 20
STREAM_CLIENTS = 2
#: (kind, weight): the REST clients' request mix (``create_plan`` set by ``plan_fraction``,
#: ``get_supervision`` takes the rest).
MIX: tuple[tuple[str, float], ...] = (
    ("get_supervision", 0.0),
    ("list_plans", 0.20),
    ("list_audit", 0.15),
    ("get_plan", 0.10),
    ("get_gains", 0.10),
    ("create_plan", 0.0),
)
_FINAL = ("done", "aborted", "fault")
#: The saturated case (issue 10): both cores busy with CPU-bound processes, four clients
#: building plans (``run(**SATURATED)``).
SATURATED: dict[str, Any] = {"hogs": 2, "rest_clients": 4, "plan_fraction": 1.0}


class _Window:
    """The load phase's end (``perf_counter``), moved on by the operator while it has fewer
    than ``min_aborts`` abort timings (up to ``latest``).

    The end lives in shared memory (a ``multiprocessing`` ``RawValue("d")``, or anything with
    a ``value``): the operator runs in a process of its own and moves it for every client.
    ``perf_counter`` is ``CLOCK_MONOTONIC`` on Linux, one clock for both processes.
    """

    def __init__(self, end: Any, latest: float, min_aborts: int = 0) -> None:
        self._end = end
        self.latest = latest
        self.min_aborts = min_aborts

    @property
    def end(self) -> float:
        return float(self._end.value)

    @end.setter
    def end(self, value: float) -> None:
        self._end.value = value


@dataclass
class _Tally:
    """What the clients saw."""

    requests: list[tuple[str, float, float]] = field(default_factory=list)  # kind, t, latency
    errors: list[str] = field(default_factory=list)
    plan_ids: list[str] = field(default_factory=list)
    #: per stream client: (arrival perf_counter, arrival time.time(), seq, workphase, run_id,
    #: depth_m, t_s, wall_time_s) per state frame
    streams: list[list[tuple]] = field(default_factory=list)
    stream_errors: list[str] = field(default_factory=list)
    runs: list[str] = field(default_factory=list)  # final workphase of each supervised run
    fault_reasons: list[str] = field(default_factory=list)  # why the faulted ones did
    abort_ms: list[float] = field(default_factory=list)  # abort request -> retracting frame
    #: per timed abort, its way through the server (``bench.abort_latency.stages_from``)
    abort_stages: list[dict[str, float]] = field(default_factory=list)


def _split(st: dict[str, float]) -> dict[str, float] | None:
    """An abort's time in three parts [ms] (None without a server timeline)."""
    if not st or "ws_sent" not in st:
        return None
    return {
        "to_handler": round(st["handler"], 1),
        "server": round(st["ws_sent"] - st["handler"], 1),
        "to_client": round(st["client_received"] - st["ws_sent"], 1),
    }


def _weights(plan_fraction: float) -> tuple[list[str], Any]:
    import numpy as np

    kinds = [k for k, _ in MIX]
    if plan_fraction >= 1.0:  # plan builds only
        return kinds, np.array([1.0 if k == "create_plan" else 0.0 for k in kinds])
    w = np.array([plan_fraction if k == "create_plan" else w for k, w in MIX])
    w[kinds.index("get_supervision")] = max(1.0 - w.sum(), 0.0)
    return kinds, w / w.sum()


async def _rest_client(
    index: int,
    base: str,
    window: _Window,
    think_s: float,
    tally: _Tally,
    seed: int,
    plan_fraction: float,
) -> None:
    import httpx
    import numpy as np

    rng = np.random.default_rng([seed, index])
    kinds, weights = _weights(plan_fraction)
    headers = {"Authorization": f"Bearer {_TOKEN}"}
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=30.0) as client:
        while time.perf_counter() < window.end:
            kind = kinds[int(rng.choice(len(kinds), p=weights))]
            if kind == "get_plan" and not tally.plan_ids:
                kind = "list_plans"
            method, path, body, expect = "GET", "", None, 200
            if kind == "get_supervision":
                path = "/api/v1/supervision"
            elif kind == "list_plans":
                path = "/api/v1/plans?limit=10"
            elif kind == "list_audit":
                path = "/api/v1/audit?limit=20"
            elif kind == "get_plan":
                path = f"/api/v1/plans/{tally.plan_ids[int(rng.integers(len(tally.plan_ids)))]}"
            elif kind == "get_gains":
                path = "/api/v1/supervision/gains"
            else:
                method, path, body, expect = "POST", "/api/v1/plans", SHORT_PLAN, 201
            t0 = time.perf_counter()
            try:
                r = await client.request(method, path, json=body)
                payload = r.json()
            except Exception as exc:  # a timeout or a dropped connection is an error
                tally.errors.append(f"{kind}: {type(exc).__name__}: {exc}")
                continue
            latency = time.perf_counter() - t0
            tally.requests.append((kind, t0, latency))
            if r.status_code != expect:
                tally.errors.append(f"{kind}: HTTP {r.status_code}: {str(payload)[:200]}")
            elif kind == "create_plan":
                tally.plan_ids.append(payload["id"])
            await asyncio.sleep(think_s)


async def _stream_client(
    url: str, window: _Window, stop: asyncio.Event, frames: list, tally: _Tally
) -> None:
    """Reads frames until ``stop`` (set once every other client is done)."""
    from websockets.asyncio.client import connect

    headers = {"Authorization": f"Bearer {_TOKEN}"}
    try:
        async with connect(url, additional_headers=headers, max_size=2**22) as ws:
            while not stop.is_set():
                try:
                    message = await asyncio.wait_for(ws.recv(), timeout=1.0)
                except TimeoutError:
                    if time.perf_counter() < window.end:
                        tally.stream_errors.append("no frame for 1 s")
                    continue
                stamp, wall = time.perf_counter(), time.time()
                f = json.loads(message)
                if f.get("type") == "state":
                    frames.append(
                        (
                            stamp,
                            wall,
                            int(f["seq"]),
                            f["workphase"],
                            f["run_id"],
                            float(f["depth_m"]),
                            float(f["t_s"]),
                            float(f["wall_time_s"]),
                        )
                    )
    except Exception as exc:
        tally.stream_errors.append(f"stream ended: {type(exc).__name__}: {exc}")


async def _operator(
    base: str,
    plan_id: str,
    window: _Window,
    tally: _Tally,
    frames: list[tuple],
    abort_base: str | None = None,
) -> None:
    """Keeps a supervised run going at speed 1 (fixed synchronizer) until the window ends:
    start, wait (on the first stream client's frames) until the needle is out, abort, time the
    abort to the first ``retracting`` frame, wait for ``aborted``, start again. The aborts go
    to ``abort_base`` (the server's operator process, ``server/supervision/operator.py``;
    None: the REST API at ``base``), as prepared bytes on a kept-alive connection, stamped
    just before they are written (``bench/_abort.py``: with ``httpx`` here, abort p50 10.2 /
    12.7 ms and max 46.7 / 26.1 over 20, against 5.0 / 4.2 and 11.7 / 12.7 with it, the runs
    alternating: its request and response handling ran on this loop beside the frame's
    stamp)."""
    import httpx

    async def first(pred, since: int, until: float) -> int | None:
        i = since
        while time.perf_counter() < until:
            while i < len(frames):
                if pred(frames[i]):
                    return i
                i += 1
            await asyncio.sleep(0.002)
        return None

    async def cycle(client: Any) -> None:
        since = len(frames)
        r = await client.post(
            "/api/v1/supervision/start",
            # the fixed synchronizer triggers on the first wave peak (within one 2 s period):
            # an abort every few seconds; the adaptive one may wait several breaths for a
            # stable one (37 s a run under load), too few aborts for a p99
            json={"plan_id": plan_id, "iterations": 2, "speed": 1.0, "synchronizer": "fixed"},
        )
        if r.status_code != 202:
            tally.errors.append(f"supervision start: HTTP {r.status_code}: {r.text[:200]}")
            await asyncio.sleep(0.5)
            return
        rid = r.json()["run_id"]
        i = await first(
            lambda f: f[4] == rid and (f[3] in _FINAL or (f[3] == "inserting" and f[5] > 1e-3)),
            since,
            window.end,
        )
        if i is None:  # the window closed first: stop the run, and let it end before the
            # next cycle (the window may be extended for more aborts; a start while this run
            # still retracts is refused with 409)
            await aborter.post()
            await first(lambda f: f[4] == rid and f[3] in _FINAL, since, time.perf_counter() + 30)
            return
        if frames[i][3] in _FINAL:  # ended before the needle was out (a fault?)
            tally.runs.append(frames[i][3])
            await fault_reason(client, frames[i][3])
            return
        t0, status, answer = await aborter.post()  # t0: just before the request's bytes
        if status != 200 or not isinstance(answer, dict) or answer.get("action") != "retract":
            tally.errors.append(f"supervision abort: HTTP {status}: {str(answer)[:200]}")
        until = min(t0 + 30.0, window.end + 15.0)
        j = await first(lambda f: f[4] == rid and f[3] != "inserting", i, until)
        if j is None or frames[j][3] != "retracting":
            tally.errors.append(f"no retracting frame after the abort of run {rid}")
        else:
            tally.abort_ms.append(1e3 * (frames[j][0] - t0))
            stages: dict[str, float] = {}
            for _ in range(3):  # the server notes the send just after it: a moment later
                r = await client.get("/api/v1/supervision")
                stages = stages_from(r.json(), t0, frames[j][0]) if r.status_code == 200 else {}
                if stages:
                    break
                await asyncio.sleep(0.02)
            tally.abort_stages.append(stages)
        k = await first(lambda f: f[4] == rid and f[3] in _FINAL, i, until)
        tally.runs.append(frames[k][3] if k is not None else "no_end")
        await fault_reason(client, tally.runs[-1])

    async def fault_reason(client: Any, final: str) -> None:
        """Why a run ended in fault, as the session says it (the stream frames do not carry
        the reason): the next start replaces it, so it is read at once."""
        if final != "fault":
            return
        r = await client.get("/api/v1/supervision")
        reason = r.json().get("reason") if r.status_code == 200 else f"HTTP {r.status_code}"
        tally.fault_reasons.append(str(reason)[:200])

    headers = {"Authorization": f"Bearer {_TOKEN}"}
    aborter = AsyncAbortClient(abort_base or base, _TOKEN)
    try:
        async with httpx.AsyncClient(base_url=base, headers=headers, timeout=30.0) as client:
            while time.perf_counter() < window.end:
                try:
                    await cycle(client)
                    if len(tally.abort_ms) < window.min_aborts:  # a longer phase: a real p99
                        window.end = max(window.end, min(window.latest, time.perf_counter() + 5))
                except (httpx.HTTPError, OSError, ValueError, KeyError) as exc:
                    tally.errors.append(f"operator: {type(exc).__name__}: {exc}")
                    await asyncio.sleep(0.5)
    finally:
        await aborter.close()


#: What the operator's process sends back (``_Tally`` fields).
_OPERATOR_FIELDS = ("errors", "stream_errors", "runs", "fault_reasons", "abort_ms", "abort_stages")


def _operator_main(
    base: str,
    abort_base: str,
    ws_url: str,
    plan_id: str,
    end: Any,
    latest: float,
    min_aborts: int,
    conn: Any,
    controller_cpu: int | None = None,
) -> None:
    """The operator and the stream client it watches, in a process of their own (started by
    :func:`_drive`): its own interpreter and event loop, so the abort is sent, and its frame
    stamped, the moment they happen, not after the 20 REST clients' turn on a shared loop (the
    last bench run lost up to 42 ms there), and kept off the controller's CPU as a console on
    another machine is (``bench._serve.kept_off``; the REST clients are load, on any CPU).
    Sends back its ``_Tally`` fields, the stream's frames and its CPU time."""
    raise_client_priority()
    window = _Window(end, latest, min_aborts)
    tally = _Tally()
    frames: list[tuple] = []
    cpu0 = time.process_time()

    async def main() -> None:
        stop = asyncio.Event()
        stream = asyncio.create_task(_stream_client(ws_url, window, stop, frames, tally))
        try:
            await _operator(base, plan_id, window, tally, frames, abort_base)
        finally:
            stop.set()
            await stream

    try:
        with kept_off(controller_cpu):
            asyncio.run(main())
    except Exception as exc:  # reported as an error of the run, never lost
        tally.errors.append(f"operator process: {type(exc).__name__}: {exc}")
    out = {name: getattr(tally, name) for name in _OPERATOR_FIELDS}
    conn.send({**out, "frames": frames, "cpu_s": time.process_time() - cpu0})
    conn.close()


async def _drive(
    base: str,
    plan_id: str,
    duration_s: float,
    think_s: float,
    seed: int,
    plan_fraction: float,
    rest_clients: int = REST_CLIENTS,
    min_aborts: int = 0,
    controller_cpu: int | None = None,
    operator_url: str | None = None,
) -> Any:
    """The load phase: the REST clients and the other stream clients on this loop, the
    operator and the stream client it watches in their own process (:func:`_operator_main`,
    off ``controller_cpu``). With ``operator_url`` (the server's operator process) the
    operator's aborts and its stream go there, and :data:`STREAM_CLIENTS` streams still load
    the REST API's port.

    Returns:
        ``(tally, start, end, operator_cpu_s)``.
    """
    ctx = multiprocessing.get_context("spawn")
    tally = _Tally(plan_ids=[plan_id])
    ws_url = base.replace("http://", "ws://") + "/api/v1/supervision/stream"
    watch_url = (operator_url or base).replace("http://", "ws://") + "/api/v1/supervision/stream"
    start = time.perf_counter()
    end = ctx.RawValue("d", start + duration_s)  # shared with the operator's process
    window = _Window(end, start + 4.0 * duration_s, min_aborts)
    receive, send = ctx.Pipe(duplex=False)
    operator = ctx.Process(
        target=_operator_main,
        args=(
            base,
            operator_url or base,
            watch_url,
            plan_id,
            end,
            window.latest,
            min_aborts,
            send,
            controller_cpu,
        ),
        name="bench-load-operator",
        daemon=True,
    )
    operator.start()
    send.close()
    tally.streams = [[] for _ in range(STREAM_CLIENTS + (operator_url is not None))]
    stop = asyncio.Event()
    streams = [
        asyncio.create_task(_stream_client(ws_url, window, stop, frames, tally))
        for frames in tally.streams[1:]
    ]
    await asyncio.gather(
        *(
            _rest_client(i, base, window, think_s, tally, seed, plan_fraction)
            for i in range(rest_clients)
        )
    )
    loop = asyncio.get_running_loop()
    # the operator ends its last cycle (at most 45 s after the window) and then reports
    report = await loop.run_in_executor(None, _receive, receive, window)
    operator.join(timeout=10)
    stop.set()
    await asyncio.gather(*streams)
    if report is None:
        tally.errors.append(f"operator process sent nothing (exit code {operator.exitcode})")
        return tally, start, window.end, 0.0
    for name in _OPERATOR_FIELDS:
        getattr(tally, name).extend(report[name])
    tally.streams[0] = report["frames"]
    return tally, start, window.end, float(report["cpu_s"])


def _receive(conn: Any, window: _Window) -> dict[str, Any] | None:
    """The operator's report, waiting up to a minute past the window's end (which it may still
    move); None when it died or never answered."""
    try:
        while time.perf_counter() < window.end + 60.0:
            if conn.poll(0.5):
                return conn.recv()
    except (EOFError, OSError):
        pass
    return None


def _stream_figures(frames: list[tuple], start: float, end: float) -> dict:
    """Frame rate at the client (every frame, idle resends included), the server's own publish
    rate and pace during the puncture, and how late frames arrive."""
    import numpy as np

    if len(frames) < 2:
        return {"frames": len(frames), "frames_per_s": 0.0, "min_1s_frames": 0}
    t = np.array([f[0] for f in frames])
    seq = np.array([f[2] for f in frames])
    window = t[(t >= start + 1.0) & (t <= end)]  # the first second: connecting, first frame
    span = max(end - (start + 1.0), 1e-9)
    bins = np.floor(window - (start + 1.0)).astype(int)
    full = int(np.floor(span))
    per_s = np.bincount(bins[bins < full], minlength=full) if full else np.zeros(0, int)
    # each snapshot once (its first arrival): delivery delay, and the puncture's publish rate
    # and pace (simulated s per wall s; the run asks for 1.0) from the server's own stamps
    fresh = [f for i, f in enumerate(frames) if i == 0 or f[2] != frames[i - 1][2]]
    delay_ms = 1e3 * np.array([f[1] - f[7] for f in fresh])
    moving = ("waiting_trigger", "inserting", "holding", "retracting")
    punct = [f for f in fresh if f[3] in moving]
    pace = publish_hz = None
    if len(punct) > 2:
        wall = np.array([f[7] for f in punct])
        sim = np.array([f[6] for f in punct])
        run = np.array([f[4] for f in punct])
        same = (run[1:] == run[:-1]) & (np.diff(wall) < 0.5)
        if same.any() and np.diff(wall)[same].sum() > 0:
            pace = float(np.diff(sim)[same].sum() / np.diff(wall)[same].sum())
            publish_hz = float(same.sum() / np.diff(wall)[same].sum())
    return {
        "frames": len(frames),
        "frames_per_s": float(window.size / span),
        "min_1s_frames": int(per_s.min()) if per_s.size else 0,
        "max_gap_ms": float(1e3 * np.diff(t).max()),
        "seq_nondecreasing": bool(np.all(np.diff(seq) >= 0)),  # idle resends repeat a seq
        "delivery_delay_ms": {
            "p50": float(np.percentile(delay_ms, 50)),
            "p99": float(np.percentile(delay_ms, 99)),
        },
        "puncture_publish_hz": publish_hz,
        "puncture_pace": pace,
    }


def run(
    duration_s: float = 30.0,
    think_s: float = 0.05,
    viewer: bool = True,
    seed: int = 0,
    plan_fraction: float = 0.025,
    rest_clients: int = REST_CLIENTS,
    hogs: int = 0,
    min_aborts: int = 0,
    plan_workers: int | None = None,
    operator: bool = True,
) -> dict[str, Any]:
    """Load the real server for ``duration_s`` seconds and report what held.

    Args:
        duration_s: Length of the load phase [s] (the server start is not counted).
        think_s: Pause of each REST client between two requests [s].
        viewer: Run the server with the viewer and its dashboard (as ``ppsr serve`` does).
        seed: Seed of the request mix.
        plan_fraction: Share of the REST requests that create a plan (1: plan builds only).
        rest_clients: REST clients.
        hogs: CPU-bound processes (``while True: pass``) run for the duration, to saturate
            the machine (the saturated case: 2 hogs, 4 clients building plans).
        min_aborts: The load phase goes on (up to 4x ``duration_s``) until the operator timed
            this many aborts (>= 20 for a meaningful p99).
        plan_workers: ``ppsr serve --plan-workers`` (None: its default, builds off the API
            process; 0: builds in the API process, as before issue 10).
        operator: ``ppsr serve``'s default, the operator process (the timed aborts and their
            stream go to it); False runs it with ``--no-operator`` (both on the REST API).

    Returns:
        ``{"name": "load", "duration_s", "rest_clients", "stream_clients", "think_s",
        "plan_fraction", "requests", "requests_per_s", "errors", "error_samples",
        "latency_ms" {p50, p95, p99, max}, "latency_ms_by_kind" {kind: {n, p50, p99}},
        "plans_created", "streams" [{frames, frames_per_s, min_1s_frames, max_gap_ms,
        seq_nondecreasing, delivery_delay_ms {p50, p99}, puncture_publish_hz,
        puncture_pace}], "stream_errors", "supervised_runs" {final workphase: count},
        "fault_reasons", "abort_to_retracting_ms" [...], "server_errors", "server_cpu_per_s",
        "client_cpu_per_s", "machine_busy_cores", "machine_steal_cores", "machine_cores",
        "viewer", "hogs",
        "controller" {priority, realtime, ticks, steps, deadline_misses, late_steps,
        late_step_fraction, late_ticks, cpu_steal_ms} (over the load phase), "wall_s"}``.
        A tick (``1 / publish_hz`` of the paced puncture, N 1 kHz control steps) is late when
        it finishes after its deadline; ``late_step_fraction`` is the share of control steps
        done in late ticks.
    """
    import httpx
    import numpy as np

    if not duration_s > 0:
        raise ValueError("duration_s must be > 0")
    if not 0.0 <= plan_fraction <= 1.0:
        raise ValueError("plan_fraction must lie in [0, 1]")
    client_nice = raise_client_priority()
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ppsr-bench-load-") as tmp:
        extra: tuple[str, ...] = (
            () if plan_workers is None else ("--plan-workers", str(plan_workers))
        )
        if not operator:
            extra = (*extra, "--no-operator")
        server = ServeProcess(Path(tmp) / "data", _TOKEN, *extra, viewer=viewer)
        try:
            headers = {"Authorization": f"Bearer {_TOKEN}"}
            with httpx.Client(base_url=server.url, headers=headers, timeout=60.0) as client:
                _wait_healthy(client)
                r = client.post("/api/v1/plans", json=SHORT_PLAN)
                r.raise_for_status()
                plan_id = r.json()["id"]
                sup0 = client.get("/api/v1/supervision").json()
                ctl0 = sup0.get("controller") or {}
                operator_url = (sup0.get("operator") or {}).get("url")
            # the load run has the dashboard open: a connected browser makes it send
            host = server.url.removeprefix("http://")
            browser = start_browser(host, _TOKEN, 3600.0) if viewer else None
            hog_procs = [  # at the ordinary priority, not this client's
                subprocess.Popen(
                    [sys.executable, "-c", "import os; os.nice(-os.nice(0))\nwhile True: pass"]
                )
                for _ in range(hogs)
            ]
            try:
                cpu0 = (_proc_cpu_s(server.proc.pid), time.process_time(), _machine_busy())
                steal0 = (_controller_cpu_steal_s(ctl0), _cpu_steal_s(None))
                t_drive = time.perf_counter()
                tally, start, end, operator_cpu_s = asyncio.run(
                    _drive(
                        server.url,
                        plan_id,
                        duration_s,
                        think_s,
                        seed,
                        plan_fraction,
                        rest_clients,
                        min_aborts,
                        ctl0.get("cpu"),
                        operator_url,
                    )
                )
                cpu1 = (_proc_cpu_s(server.proc.pid), time.process_time(), _machine_busy())
                steal1 = (_controller_cpu_steal_s(ctl0), _cpu_steal_s(None))
                t_drive = time.perf_counter() - t_drive
            finally:
                for hog in hog_procs:
                    hog.kill()
                    hog.wait()
                dashboard = _close_browser(browser)
            with httpx.Client(base_url=server.url, headers=headers, timeout=60.0) as client:
                ctl1 = client.get("/api/v1/supervision").json().get("controller") or {}
        finally:
            server.stop()
            stderr = server.stderr_text()
    lat = 1e3 * np.array([x[2] for x in tally.requests]) if tally.requests else np.zeros(1)
    by_kind: dict[str, dict[str, float]] = {}
    for kind, _ in MIX:
        ks = 1e3 * np.array([x[2] for x in tally.requests if x[0] == kind])
        if ks.size:
            by_kind[kind] = {
                "n": int(ks.size),
                "p50": float(np.percentile(ks, 50)),
                "p99": float(np.percentile(ks, 99)),
            }
    server_errors = [line for line in stderr.splitlines() if "Traceback" in line or "ERROR" in line]
    runs: dict[str, int] = {}
    for final in tally.runs:
        runs[final] = runs.get(final, 0) + 1
    return {
        "name": "load",
        "duration_s": float(end - start),
        "rest_clients": rest_clients,
        "stream_clients": STREAM_CLIENTS,
        "aborts_via": "api" if operator_url is None else "operator",
        "think_s": think_s,
        "plan_fraction": plan_fraction,
        "plan_workers": plan_workers,
        "fault_reasons": tally.fault_reasons,
        "requests": len(tally.requests),
        "requests_per_s": len(tally.requests) / (end - start),
        "errors": len(tally.errors),
        "error_samples": tally.errors[:5],
        "latency_ms": {
            "p50": float(np.percentile(lat, 50)),
            "p95": float(np.percentile(lat, 95)),
            "p99": float(np.percentile(lat, 99)),
            "max": float(lat.max()),
        },
        "latency_ms_by_kind": by_kind,
        "plans_created": len(tally.plan_ids) - 1,
        "streams": [_stream_figures(frames, start, end) for frames in tally.streams],
        "stream_errors": tally.stream_errors[:5],
        "supervised_runs": runs,
        "abort_to_retracting_ms": [round(x, 1) for x in tally.abort_ms],
        # where each abort's time went: client -> handler (the request's way in, the
        # operator's own event loop included), handler -> ws_sent (the server and the
        # controller), ws_sent -> the stream client's stamp (its event loop included)
        "abort_split_ms": [_split(st) for st in tally.abort_stages],
        "abort_stages_ms": stage_summary([st for st in tally.abort_stages if st]),
        "client_nice": client_nice,
        "server_errors": server_errors[:5],
        # CPU seconds per second of load: the server process, the client processes (REST
        # clients and operator), and the whole machine (all cores; 2.0 = both of 2 cores
        # busy), to tell a saturated server from one starved by other processes
        "server_cpu_per_s": (cpu1[0] - cpu0[0]) / t_drive,
        "client_cpu_per_s": (cpu1[1] - cpu0[1] + operator_cpu_s) / t_drive,
        "machine_busy_cores": (cpu1[2] - cpu0[2]) / t_drive,
        # what the hypervisor took from this machine's CPUs, all of them, over the load phase
        "machine_steal_cores": _minus(steal1[1], steal0[1], 1.0 / t_drive),
        "machine_cores": os.cpu_count(),
        "viewer": viewer,
        # what a browser on the dashboard got over the load phase (it idles between runs:
        # a frame goes out only for a new snapshot)
        "dashboard": dashboard,
        "hogs": hogs,
        "controller": _controller_figures(ctl0, ctl1, _minus(steal1[0], steal0[0])),
        "wall_s": time.perf_counter() - t_start,
    }


def _close_browser(proc: subprocess.Popen[str] | None) -> dict[str, Any] | None:
    """Stop the dashboard's browser (``bench.viewer_cpu.start_browser``); what it got."""
    if proc is None:
        return None
    proc.terminate()
    try:
        out, _ = proc.communicate(timeout=30.0)
        return browser_rates(json.loads(out.strip().splitlines()[-1]))
    except (subprocess.TimeoutExpired, ValueError, IndexError):
        proc.kill()
        proc.wait()
        return {"error": "the dashboard browser gave no figures"}


def _controller_figures(
    before: dict[str, Any], after: dict[str, Any], steal_s: float | None = None
) -> dict[str, Any]:
    """The controller's priority and its deadline figures over the load phase: where the late
    ticks' time went (``late_ticks``: the worst since the controller started and the sum over
    the phase, ``server/supervision/ticktime.py``) and the time the hypervisor took from the
    controller's CPU (``cpu_steal_ms``, /proc/stat; None where unknown)."""
    steps = after.get("steps", 0) - before.get("steps", 0)
    late = after.get("late_steps", 0) - before.get("late_steps", 0)
    return {
        "priority": after.get("priority"),
        "realtime": after.get("realtime"),
        "cpu": after.get("cpu"),
        "ticks": after.get("ticks", 0) - before.get("ticks", 0),
        "deadline_misses": after.get("deadline_misses", 0) - before.get("deadline_misses", 0),
        "steps": steps,
        "late_steps": late,
        "late_step_fraction": (late / steps) if steps else None,
        "worst_late_ms": after.get("worst_late_ms"),
        "late_ticks": _late_ticks_over(before.get("late_ticks"), after.get("late_ticks")),
        "cpu_steal_ms": None if steal_s is None else 1e3 * steal_s,
    }


def _late_ticks_over(before: dict[str, Any] | None, after: dict[str, Any] | None) -> Any:
    """The late ticks' breakdown over the phase: the count and sums after minus before; the
    worst is the controller's since it started (None without a breakdown)."""
    if not after or not after.get("total"):
        return None
    prior = (before or {}).get("total") or {}
    total = {k: v - prior.get(k, 0.0) for k, v in after["total"].items() if v is not None}
    return {
        "count": after["count"] - (before or {}).get("count", 0),
        "total": total,
        "worst": after.get("worst"),
    }


def _minus(after: float | None, before: float | None, scale: float = 1.0) -> float | None:
    return None if after is None or before is None else scale * (after - before)


def _controller_cpu_steal_s(controller: dict[str, Any]) -> float | None:
    """:func:`_cpu_steal_s` of the controller's own CPU (``GET /supervision``'s
    ``controller.cpu``); None when it has none (no CPU partition)."""
    cpu = controller.get("cpu")
    return None if cpu is None else _cpu_steal_s(int(cpu))


def _proc_stat_ticks(name: str = "cpu") -> list[int] | None:
    """The tick counters of /proc/stat's line ``name`` (``cpu``: all CPUs, ``cpu<N>``: one),
    in ``SC_CLK_TCK`` units; None where there is no such line (or no /proc)."""
    try:
        lines = Path("/proc/stat").read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        fields = line.split()
        if fields and fields[0] == name:
            return [int(x) for x in fields[1:]]
    return None


def _cpu_steal_s(cpu: int | None) -> float | None:
    """Seconds the hypervisor has taken from ``cpu`` so far (None: from all CPUs together;
    the steal column of /proc/stat); None where unknown."""
    ticks = _proc_stat_ticks("cpu" if cpu is None else f"cpu{int(cpu)}")
    if ticks is None or len(ticks) < 8:
        return None
    return ticks[7] / os.sysconf("SC_CLK_TCK")


def _proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc; 0 elsewhere)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0.0
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _machine_busy() -> float:
    """Busy CPU seconds of the whole machine so far, all cores (Linux /proc/stat; 0 elsewhere)."""
    ticks = _proc_stat_ticks()
    if ticks is None:
        return 0.0
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)  # idle + iowait
    return (sum(ticks[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _wait_healthy(client: Any) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if client.get("/api/v1/health").status_code == 200:
                return
        except Exception:
            pass
        time.sleep(0.05)
    raise RuntimeError("the bench server never became healthy")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0, help="load phase [s]")
    parser.add_argument("--think", type=float, default=0.05, help="client think time [s]")
    parser.add_argument("--plans", type=float, default=0.025, help="share creating plans")
    parser.add_argument("--clients", type=int, default=REST_CLIENTS, help="REST clients")
    parser.add_argument("--hogs", type=int, default=0, help="CPU-bound processes alongside")
    parser.add_argument(
        "--saturated", action="store_true", help="the saturated case: 2 hogs, 4 plan builders"
    )
    parser.add_argument("--aborts", type=int, default=0, help="abort timings to wait for")
    parser.add_argument("--no-viewer", action="store_true")
    parser.add_argument("--plan-workers", type=int, default=None, help="ppsr serve's")
    args = parser.parse_args(argv)
    if args.saturated:
        args.hogs, args.clients, args.plans = SATURATED["hogs"], SATURATED["rest_clients"], 1.0
    report = run(
        args.duration,
        args.think,
        not args.no_viewer,
        plan_fraction=args.plans,
        rest_clients=args.clients,
        hogs=args.hogs,
        min_aborts=args.aborts,
        plan_workers=args.plan_workers,
    )
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
