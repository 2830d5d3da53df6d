"""Plans of the server: stored specs -> PlanSpec -> Plan, built once and kept in an LRU cache.

A plan is stored with its *source document* (``PlanRecord.spec``), from which the PlanSpec is
rebuilt exactly after a restart (``spec_from_source``). Two forms, both JSON:

- ``{"version": 1, "source": "scenario", "scenario": "paper", "overrides": {...}}``: a
  built-in scenario (``PlanSpec.scenario``) with optional ``cycles``, ``standoff_m``,
  ``control_rate_hz`` (applied with ``PlanSpec.replace``, as ``ppsr plan --scenario``) and
  ``breathing`` (same keys as a request document's ``breathing``; fields not given keep the
  scenario's values);
- ``{"version": 1, "source": "request", "request": {...}}``: a plan request document exactly
  as ``ppsr plan FILE.json`` reads it (``ppsr_core.planning.spec_from_request``), so the CLI
  and the API agree. A ``registration_id`` in ``POST /plans`` is resolved into the
  ``registration`` object of that document (the stored registration's request), so the
  document alone rebuilds the plan, TRE included.

:class:`PlanProvider` is what the routes, the supervision session and the simulation worker's
parent use: ``get(plan_id) -> (Plan, PlanSpec)``. Thread-safe: one build at a time per plan id
(concurrent ``get`` of the same id build it once), different ids build concurrently (each
``build_plan`` call works on a private robot copy).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING, Any

from ppsr_core.errors import InvalidInputError
from server.store import SYSTEM_ACTOR, NotFoundError, PlanRecord, Store

if TYPE_CHECKING:  # pragma: no cover
    from ppsr_core.control.gains import Gains
    from ppsr_core.planning import Plan, PlanSpec

logger = logging.getLogger("ppsr.server")

#: Version of the stored source document.
SOURCE_VERSION = 1
#: Overrides a scenario accepts in ``POST /plans``.
SCENARIO_OVERRIDES: frozenset[str] = frozenset(
    {"cycles", "standoff_m", "control_rate_hz", "breathing"}
)
#: Largest plan accepted (control samples, both ends included): bounds memory and build time.
MAX_PLAN_SAMPLES = 120_001
#: Keys of a stored registration request that a plan request's ``registration`` object takes.
_REGISTRATION_KEYS = (
    "fiducials_ct",
    "fiducials_marker",
    "units",
    "fre_threshold_mm",
    "fle_mm",
    "joint_positions_rad",
)
#: Name of the plan ``ppsr serve --demo`` creates.
DEMO_PLAN_NAME = "demo"


class PlanNotFoundError(NotFoundError, KeyError):
    """No stored plan with that id: a :class:`~server.store.NotFoundError` (HTTP 404) that is
    also a ``KeyError`` (what ``PlanProvider.get`` callers such as the session catch)."""

    def __init__(self, plan_id: str) -> None:
        super().__init__("plan", plan_id)

    def __str__(self) -> str:
        return str(self.args[0])


# --- source documents -> PlanSpec -----------------------------------------------------------


def scenario_source(name: str, overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The source document of a built-in scenario with optional overrides.

    Raises:
        InvalidInputError: An override the scenario does not accept.
    """
    extra = dict(overrides or {})
    unknown = sorted(set(extra) - SCENARIO_OVERRIDES)
    if unknown:
        raise InvalidInputError(
            f"a scenario takes only {', '.join(sorted(SCENARIO_OVERRIDES))} as overrides; "
            f"got {', '.join(unknown)}",
            unknown=unknown,
        )
    return {"version": SOURCE_VERSION, "source": "scenario", "scenario": name, "overrides": extra}


def request_source(request: Mapping[str, Any]) -> dict[str, Any]:
    """The source document of a plan request document (as ``ppsr plan FILE.json``)."""
    return {"version": SOURCE_VERSION, "source": "request", "request": dict(request)}


def registration_request(record_request: Mapping[str, Any]) -> dict[str, Any]:
    """A plan request's ``registration`` object from a stored registration's request body."""
    return {
        k: record_request[k]
        for k in _REGISTRATION_KEYS
        if k in record_request and record_request[k] is not None
    }


def _scenario_breathing(spec: PlanSpec, b: Mapping[str, Any]) -> dict[str, Any]:
    """PlanSpec changes for breathing overrides of a scenario (missing fields keep its values).

    Same keys and meaning as a request document's ``breathing`` object.
    """
    from ppsr_core.physiology import BreathingModel, HeartbeatModel
    from ppsr_core.planning.request import BREATHING_KEYS

    unknown = sorted(set(b) - set(BREATHING_KEYS))
    if unknown:
        raise InvalidInputError(f"unknown key(s) in breathing: {', '.join(unknown)}")
    if "exponent" in b and "exponent_n" in b:
        raise InvalidInputError("breathing: give exponent or exponent_n, not both")
    base = spec.breathing
    changes: dict[str, Any] = {
        "breathing": BreathingModel(
            period_s=b.get("period_s", base.period_s),
            exponent_n=b.get("exponent_n", b.get("exponent", base.exponent_n)),
            phase_rad=b.get("phase_rad", base.phase_rad),
        )
    }
    beat = {k: b[k] for k in ("rate_bpm", "amplitude_mm") if k in b}
    if "heartbeat" in b:
        hb = b["heartbeat"]
        if hb is False:
            if beat:
                raise InvalidInputError("breathing: rate_bpm/amplitude_mm need heartbeat on")
            changes["heartbeat"] = None
        elif hb is True or hb in ("human", "pig"):
            preset = HeartbeatModel.pig() if hb == "pig" else HeartbeatModel.human()
            changes["heartbeat"] = HeartbeatModel(
                rate_bpm=beat.get("rate_bpm", preset.rate_bpm),
                amplitude_mm=beat.get("amplitude_mm", preset.amplitude_mm),
            )
        else:
            raise InvalidInputError('breathing.heartbeat must be true, false, "human" or "pig"')
    elif beat:
        if spec.heartbeat is None:
            raise InvalidInputError(
                "breathing: rate_bpm/amplitude_mm need heartbeat on (this scenario has none)"
            )
        changes["heartbeat"] = HeartbeatModel(
            rate_bpm=beat.get("rate_bpm", spec.heartbeat.rate_bpm),
            amplitude_mm=beat.get("amplitude_mm", spec.heartbeat.amplitude_mm),
        )
    for key in ("skin_heartbeat_fraction", "hysteresis_mm"):
        if key in b:
            changes[key] = b[key]
    return changes


def spec_from_source(source: Mapping[str, Any]) -> PlanSpec:
    """Rebuild the PlanSpec of a stored source document (module docstring).

    Raises:
        InvalidInputError: A malformed document, or inputs the planner refuses
            (``InvalidPlanError`` for bad cycles, ...); registration errors for a refused
            ``registration`` object.
    """
    from ppsr_core.planning import PlanSpec, spec_from_request

    if not isinstance(source, Mapping) or source.get("version") != SOURCE_VERSION:
        raise InvalidInputError(f"unsupported plan source document (version {SOURCE_VERSION})")
    kind = source.get("source")
    if kind == "request":
        return spec_from_request(source.get("request"))
    if kind != "scenario":
        raise InvalidInputError(f"unknown plan source {kind!r}")
    overrides = dict(source.get("overrides") or {})
    spec = PlanSpec.scenario(str(source.get("scenario")))
    changes = {
        k: overrides[k] for k in ("cycles", "standoff_m", "control_rate_hz") if k in overrides
    }
    if "breathing" in overrides:
        changes.update(_scenario_breathing(spec, overrides["breathing"]))
    return spec.replace(**changes) if changes else spec


def check_gains_for_source(gains: Gains, source: Mapping[str, Any]) -> Gains:
    """Refuse feedback gains that are unstable at the control rate of a stored plan source
    (``UnstableGainsError``, 422, naming the gain, the rate and the limit)."""
    from ppsr_core.control.stability import check_stable

    return check_stable(gains, spec_from_source(source).control_rate_hz)


def check_plan_size(spec: PlanSpec) -> None:
    """Refuse plans over :data:`MAX_PLAN_SAMPLES` samples (InvalidInputError)."""
    if spec.n_samples > MAX_PLAN_SAMPLES:
        raise InvalidInputError(
            f"the plan would have {spec.n_samples} samples ({spec.duration_s:g} s at "
            f"{spec.control_rate_hz:g} Hz); at most {MAX_PLAN_SAMPLES} are accepted",
            n_samples=spec.n_samples,
            max_samples=MAX_PLAN_SAMPLES,
        )


def build_from_source(source: Mapping[str, Any]) -> tuple[Plan, PlanSpec]:
    """Spec and plan of a source document (the worker's child process calls this too).

    Raises:
        PPSRError: Invalid inputs (422), unreachable targets, depth beyond stroke.
    """
    from ppsr_core.planning import build_plan

    spec = spec_from_source(source)
    check_plan_size(spec)
    return build_plan(spec), spec


# --- building off the API process --------------------------------------------------------------

#: Niceness of the plan-building processes: background work, below the API process (``ppsr
#: serve`` runs it at nice -5) and the controller process. At nice 0, beside two CPU-bound
#: processes and four clients building plans, the server's heartbeat thread was starved past
#: the controller's 200 ms dead-man in 9 of 15 supervised runs (1 in 10 at nice 10).
BUILD_NICE = 10


def _build_worker_init(parent_pid: int, cpus: frozenset[int] | None = None) -> None:
    """Initializer of a plan-building process: its priority and CPUs (``cpus``, None: those
    it inherited), Ctrl-C left to the parent, and an exit as soon as the parent is gone (a
    killed server leaves no builder behind)."""
    from ppsr_core._process import start_parent_watch
    from server.cpus import batch_work

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    batch_work(cpus)  # where SCHED_BATCH is refused, the lowered priority below still applies
    try:
        os.nice(BUILD_NICE - os.nice(0))
    except OSError:  # pragma: no cover - a raised priority could not be lowered
        pass
    start_parent_watch(parent_pid)


def _ready() -> int:
    """What a warm-up task runs: the import of the planner, once per process."""
    import ppsr_core.planning  # noqa: F401

    return os.getpid()


class PlanBuildPool:
    """Plan builds in ``workers`` background processes instead of the API process.

    A build is ~0.1-0.3 s of CPU, much of it inside pinocchio calls that hold the GIL; in the
    API process it would hold up the event loop, the abort route and the stream behind it
    (README.md, "The controller process": the abort's way through the server). Here the API
    thread that serves ``POST /plans`` only waits (GIL released) for the pickled
    ``(Plan, PlanSpec)`` of a process at nice :data:`BUILD_NICE`. Deliberate errors
    (:class:`~ppsr_core.errors.PPSRError`) cross back as themselves. A worker that dies breaks
    the pool: it is replaced and the build tried once more on the new one; a second death is
    an error.

    Args:
        workers: Number of processes (>= 1), started with ``spawn`` on the first build (or
            :meth:`warm`).
        cpus: The CPUs of the building processes (``CpuPartition.everywhere``: batch work,
            never confined with the server's threads); None: those they inherit.
    """

    def __init__(self, workers: int = 2, *, cpus: frozenset[int] | None = None) -> None:
        if int(workers) < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self._cpus = cpus
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None
        self._closed = False
        self.restarts = 0
        """Number of times a broken pool was replaced (a worker died)."""

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._closed:
                raise RuntimeError("the plan-building pool is closed")
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=self.workers,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_build_worker_init,
                    initargs=(os.getpid(), self._cpus),
                )
            return self._pool

    def warm(self) -> None:
        """Start the processes now (in the background) so the first build does not wait."""
        pool = self._executor()
        for _ in range(self.workers):
            pool.submit(_ready)

    def pids(self) -> list[int]:
        """Pids of the live building processes (for tests and the fault-injection suite)."""
        with self._lock:
            pool = self._pool
        procs = getattr(pool, "_processes", None) or {}
        return sorted(int(pid) for pid, proc in dict(procs).items() if proc.is_alive())

    def build(self, source: Mapping[str, Any]) -> tuple[Plan, PlanSpec]:
        """:func:`build_from_source` in a building process.

        Raises:
            PPSRError: The planner refused the inputs (as :func:`build_from_source`).
            RuntimeError: The pool is closed, or the build killed its worker twice.
        """
        doc = dict(source)
        for attempt in (1, 2):
            pool = self._executor()
            try:
                return pool.submit(build_from_source, doc).result()
            except BrokenProcessPool:
                with self._lock:
                    if self._pool is pool:
                        self._pool = None
                        self.restarts += 1
                pool.shutdown(wait=False, cancel_futures=True)
                logger.error("a plan-building process died (attempt %d of 2)", attempt)
        raise RuntimeError("the plan build killed its worker process twice")

    def close(self) -> None:
        """Stop the processes (a build in flight is abandoned); later builds raise."""
        with self._lock:
            pool, self._pool, self._closed = self._pool, None, True
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)


# --- the provider ---------------------------------------------------------------------------


class PlanProvider:
    """Builds and caches Plan objects from the specs in the store (LRU, thread-safe).

    Args:
        store: The open store the plans live in.
        maxsize: Number of built plans kept in memory (a 1 kHz, 8 s plan is ~2 MB).
        build: What turns a source document into ``(Plan, PlanSpec)``: by default
            :func:`build_from_source` in the calling thread; ``ppsr serve`` passes
            :meth:`PlanBuildPool.build` so builds run off the API process.
    """

    def __init__(
        self,
        store: Store,
        *,
        maxsize: int = 8,
        build: Callable[[Mapping[str, Any]], tuple[Plan, PlanSpec]] | None = None,
    ) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self._build = build if build is not None else build_from_source
        self._store = store
        self._maxsize = int(maxsize)
        self._lock = threading.Lock()
        self._cache: OrderedDict[str, tuple[Plan, PlanSpec]] = OrderedDict()
        self._building: dict[str, threading.Lock] = {}
        self.builds = 0
        """Number of plans built from the store (cache misses), for tests and metrics."""

    @property
    def store(self) -> Store:
        """The store the plans live in."""
        return self._store

    def record(self, plan_id: str) -> PlanRecord:
        """The stored plan. Raises :class:`PlanNotFoundError`."""
        try:
            return self._store.get_plan(plan_id)
        except NotFoundError:
            raise PlanNotFoundError(plan_id) from None

    def get(self, plan_id: str) -> tuple[Plan, PlanSpec]:
        """The built plan and its spec; built from the stored source on a cache miss.

        Raises:
            PlanNotFoundError: No plan with that id (a KeyError; HTTP 404).
            PPSRError: The stored source no longer builds (e.g. after a planner change).
        """
        with self._lock:
            hit = self._cache.get(plan_id)
            if hit is not None:
                self._cache.move_to_end(plan_id)
                return hit
            gate = self._building.setdefault(plan_id, threading.Lock())
        with gate:
            with self._lock:
                hit = self._cache.get(plan_id)
                if hit is not None:
                    self._cache.move_to_end(plan_id)
                    return hit
            try:
                record = self.record(plan_id)
                built = self._build(record.spec)
                with self._lock:
                    self.builds += 1
                self._put(plan_id, built)
                return built
            finally:
                with self._lock:
                    self._building.pop(plan_id, None)

    def create(
        self,
        source: Mapping[str, Any],
        *,
        actor: str,
        name: str | None = None,
        registration_id: str | None = None,
    ) -> tuple[PlanRecord, Plan]:
        """Build a plan from a source document, store it (spec and summary), cache it.

        Args:
            source: A source document (:func:`scenario_source`, :func:`request_source`).
            actor: Token name of the caller.
            name: Record name (default: the spec's name, e.g. ``"paper"``).
            registration_id: The stored registration the plan was built from, if any.

        Raises:
            PPSRError: The planner refused the inputs (nothing is stored then).
            NotFoundError: ``registration_id`` names no stored registration.
        """
        plan, spec = self._build(source)
        record = self._store.create_plan(
            name=name or spec.name,
            spec=source,
            summary=plan.summary(),
            actor=actor,
            registration_id=registration_id,
        )
        self._put(record.id, (plan, spec))
        return record, plan

    def cached_ids(self) -> list[str]:
        """Ids of the plans in memory, least recently used first."""
        with self._lock:
            return list(self._cache)

    def _put(self, plan_id: str, built: tuple[Plan, PlanSpec]) -> None:
        with self._lock:
            self._cache[plan_id] = built
            self._cache.move_to_end(plan_id)
            while len(self._cache) > self._maxsize:
                self._cache.popitem(last=False)


def find_plan_by_name(store: Store, name: str) -> PlanRecord | None:
    """The newest stored plan with that record name, or None."""
    offset = 0
    while True:
        page = store.list_plans(limit=1000, offset=offset)
        for record in page.items:
            if record.name == name:
                return record
        offset += len(page.items)
        if not page.items or offset >= page.total:
            return None


def ensure_demo_plan(provider: PlanProvider, scenario: str) -> tuple[PlanRecord, bool]:
    """The plan named :data:`DEMO_PLAN_NAME`, created from ``scenario`` if none exists.

    Returns:
        ``(record, created)``.
    """
    existing = find_plan_by_name(provider.store, DEMO_PLAN_NAME)
    if existing is not None:
        return existing, False
    record, _ = provider.create(scenario_source(scenario), actor=SYSTEM_ACTOR, name=DEMO_PLAN_NAME)
    return record, True
