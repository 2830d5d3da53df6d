"""Wire models (pydantic): the single source of the OpenAPI document's schemas.

Families follow ``<Thing>Create`` (request body) / ``<Thing>Public`` (response). Request models
refuse unknown fields, are strict about types (no ``"1.0"`` strings or booleans for numbers),
and refuse non-finite numbers: Python's JSON parser accepts the literals ``NaN``, ``Infinity``
and overflowing ones such as ``1e400``; :data:`FiniteFloat` turns them into a 422.

Error bodies (see ``server/errors.py``):

- domain, 400, 401, 404, 405, 409, 413, 500: ``{"detail": {"code", "message", "details"}}``
  (:class:`ErrorBody`);
- request validation (422): FastAPI's list format ``{"detail": [{"loc", "msg", "type",
  "ctx"?}, ...]}`` (:class:`ValidationErrorBody`), without the offending ``input`` echoed back.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from server.store import AuditEntry, Page, PlanRecord, RegistrationRecord, SimulationRecord

#: Largest coordinate magnitude accepted anywhere [m] (|x| < 1e4 m).
MAX_COORD_M = 1.0e4
#: Field-level bound on raw numbers, in the largest unit accepted (mm).
_MAX_RAW = MAX_COORD_M * 1000.0
#: Fiducial count bounds.
MIN_FIDUCIALS, MAX_FIDUCIALS = 3, 64

_UNIT_SCALE_M = {"m": 1.0, "mm": 1.0e-3}

FiniteFloat = Annotated[float, Field(allow_inf_nan=False, gt=-_MAX_RAW, lt=_MAX_RAW)]
"""A finite float with |x| < 1e7 (the tighter per-unit bound is checked by the model)."""

Point3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
"""A 3-vector ``[x, y, z]``."""

Matrix4 = Annotated[
    list[Annotated[list[float], Field(min_length=4, max_length=4)]],
    Field(min_length=4, max_length=4),
]
"""A homogeneous 4x4 transform, row-major."""

Units = Literal["m", "mm"]


class RequestModel(BaseModel):
    """Base of every request body: unknown fields, non-finite numbers and loose types refused."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class ResponseModel(BaseModel):
    """Base of every response body."""

    model_config = ConfigDict(extra="forbid")


def _page_fields(page: Page[Any], convert: Callable[[Any], Any]) -> dict[str, Any]:
    """The fields of a ``*Page`` response from a store page, each item through ``convert``."""
    return {
        "items": [convert(item) for item in page.items],
        "total": page.total,
        "limit": page.limit,
        "offset": page.offset,
    }


def _check_points_m(
    points: list[list[float]] | None, units: str, name: str, *, indexed: bool = True
) -> None:
    if points is None:
        return
    scale = _UNIT_SCALE_M[units]
    for i, point in enumerate(points):
        for value in point:
            if abs(value) * scale >= MAX_COORD_M:
                where = f"{name}[{i}]" if indexed else name
                raise ValueError(
                    f"{where} has a coordinate of {value} {units}; "
                    f"|x| must stay below {MAX_COORD_M:g} m"
                )


# --- errors -------------------------------------------------------------------------------


class ErrorDetail(ResponseModel):
    """What went wrong: machine-readable ``code``, one-line ``message``, data in ``details``."""

    code: str = Field(examples=["degenerate_fiducials"])
    message: str
    details: dict[str, Any] = Field(default_factory=dict)


class ErrorBody(ResponseModel):
    """The error body of every non-validation error."""

    detail: ErrorDetail


class ValidationErrorItem(ResponseModel):
    """One problem found while validating a request (FastAPI's format, ``input`` omitted)."""

    loc: list[str | int]
    msg: str
    type: str
    ctx: dict[str, Any] | None = None


class ValidationErrorBody(ResponseModel):
    """422 body of a request that fails validation."""

    detail: list[ValidationErrorItem]


# --- health -------------------------------------------------------------------------------


class HealthPublic(ResponseModel):
    """Liveness and readiness. ``status`` is ``"degraded"`` (HTTP 503) when the store fails."""

    status: Literal["ok", "degraded"]
    version: str
    store_ok: bool


# --- registrations ------------------------------------------------------------------------


class RegistrationCreate(RequestModel):
    """CT-marker registration request: the body of ``POST /registrations``, the same document
    as ``ppsr register FILE.json``.

    ``fiducials_ct``: ball centres found in the CT, any order, (N, 3) in ``units``.
    ``fiducials_marker``: the marker model in O_M, (N, 3) in ``units``; default: the robot's
    4-ball marker M. ``joint_positions_rad``: the arm joints when the CT was taken (6 [rad], or
    7 with the actuator position [m] last), which place the marker in the robot frame; default:
    the robot's home configuration. ``targets_ct``: points (CT, ``units``) at which to predict
    the target registration error.
    """

    fiducials_ct: Annotated[list[Point3], Field(min_length=MIN_FIDUCIALS, max_length=MAX_FIDUCIALS)]
    fiducials_marker: (
        Annotated[list[Point3], Field(min_length=MIN_FIDUCIALS, max_length=MAX_FIDUCIALS)] | None
    ) = None
    units: Units = "m"
    joint_positions_rad: (
        Annotated[
            list[Annotated[float, Field(allow_inf_nan=False, ge=-10.0, le=10.0)]],
            Field(min_length=6, max_length=7),
        ]
        | None
    ) = None
    targets_ct: Annotated[list[Point3], Field(min_length=1, max_length=64)] | None = None
    fle_mm: Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=10.0)] = 0.25
    """RMS fiducial localisation error assumed for the TRE prediction [mm]."""
    fre_threshold_mm: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=100.0)] = 1.0
    """Refuse the registration (422 ``fre_above_threshold``) above this FRE [mm]."""

    @model_validator(mode="after")
    def _check_bounds(self) -> RegistrationCreate:
        _check_points_m(self.fiducials_ct, self.units, "fiducials_ct")
        _check_points_m(self.fiducials_marker, self.units, "fiducials_marker")
        _check_points_m(self.targets_ct, self.units, "targets_ct")
        return self


class RegistrationPublic(ResponseModel):
    """A stored registration (the ``ppsr register --json`` object plus ``id``/``created_at``).

    Transforms are 4x4 [m] and map the right-hand frame into the left-hand one.
    """

    id: str
    created_at: str
    T_marker_ct: Matrix4
    """CT -> marker frame O_M."""
    T_robot_marker: Matrix4
    """Marker frame O_M -> robot frame O_R at ``joint_positions_rad``."""
    T_robot_ct: Matrix4
    """CT -> robot frame O_R (``T_robot_marker @ T_marker_ct``)."""
    fre_mm: float
    fre_threshold_mm: float
    residuals_mm: list[float]
    """Per model ball, in model order [mm]."""
    matched_order: list[int]
    """``fiducials_ct[matched_order[i]]`` is model ball ``i``."""
    fle_mm: float
    n_fiducials: int
    units: Units
    joint_positions_rad: list[float]
    """The full q used (7: six arm joints [rad], actuator [m])."""
    joint_positions_source: Literal["input", "q_home"]
    targets_ct: list[list[float]] | None = None
    """The requested targets, CT frame [m]."""
    targets_robot: list[list[float]] | None = None
    """The same targets in the robot frame [m]."""
    tre_mm: list[float] | None = None
    """Predicted TRE at each target [mm]."""

    @classmethod
    def from_record(cls, record: RegistrationRecord) -> RegistrationPublic:
        """The wire form of a stored registration."""
        known = {k: v for k, v in record.result.items() if k in cls.model_fields}
        return cls(**{**known, "id": record.id, "created_at": record.created_at})


class RegistrationPage(ResponseModel):
    """Registrations, newest first."""

    items: list[RegistrationPublic]
    total: int
    limit: int
    offset: int

    @classmethod
    def from_page(cls, page: Page[RegistrationRecord]) -> RegistrationPage:
        return cls(**_page_fields(page, RegistrationPublic.from_record))


# --- audit --------------------------------------------------------------------------------


class AuditEntryPublic(ResponseModel):
    """One audit entry: ``at`` (UTC ISO 8601), ``actor`` (token name), what and before -> after."""

    id: int
    at: str
    actor: str
    action: str
    before: str | None
    after: str | None
    details: dict[str, Any]

    @classmethod
    def from_entry(cls, entry: AuditEntry) -> AuditEntryPublic:
        return cls(
            id=entry.id,
            at=entry.at,
            actor=entry.actor,
            action=entry.action,
            before=entry.before,
            after=entry.after,
            details=entry.details,
        )


class AuditPage(ResponseModel):
    """Audit entries, newest first."""

    items: list[AuditEntryPublic]
    total: int
    limit: int
    offset: int

    @classmethod
    def from_page(cls, page: Page[AuditEntry]) -> AuditPage:
        return cls(**_page_fields(page, AuditEntryPublic.from_entry))


# --- documented error responses (for the routes' ``responses=``) -------------------------

AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "A body that cannot be decoded (e.g. not UTF-8)."},
    401: {"model": ErrorBody, "description": "Missing or unknown bearer token."},
    413: {"model": ErrorBody, "description": "Request body over the size limit."},
}
VALIDATION_RESPONSES: dict[int | str, dict[str, Any]] = {
    422: {"model": ValidationErrorBody, "description": "The request failed validation."},
}
UNPROCESSABLE_RESPONSES: dict[int | str, dict[str, Any]] = {
    422: {
        "model": ValidationErrorBody | ErrorBody,
        "description": "The request failed validation (list body), or the domain refused it "
        "(``{code, message, details}`` body: degenerate fiducials, FRE above threshold, ...).",
    },
}
NOT_FOUND_RESPONSES: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorBody, "description": "No record with that id."},
}
CONFLICT_RESPONSES: dict[int | str, dict[str, Any]] = {
    409: {"model": ErrorBody, "description": "The current state does not allow this command."},
}


# --- plans --------------------------------------------------------------------------------

#: Largest number of points ``GET /plans/{id}/trajectory`` returns.
MAX_TRAJECTORY_POINTS = 10_001


class PlanScanPoints(RequestModel):
    """The lesion (focus) and the skin marker M2 in one scan, [x, y, z] in ``units``."""

    focus: Point3
    skin_marker: Point3


class PlanScans(RequestModel):
    """The two scans: end of expiration and end of inhalation."""

    expiration: PlanScanPoints
    inhalation: PlanScanPoints


class PlanBreathing(RequestModel):
    """Breathing (Lujan) and heartbeat parameters; as the ``breathing`` object of
    ``ppsr plan FILE.json``. With a scenario, fields left out keep the scenario's values."""

    period_s: FiniteFloat | None = None
    exponent_n: int | None = None
    exponent: int | None = None
    """Alias of ``exponent_n``."""
    phase_rad: FiniteFloat | None = None
    heartbeat: bool | Literal["human", "pig"] | None = None
    rate_bpm: FiniteFloat | None = None
    amplitude_mm: FiniteFloat | None = None
    skin_heartbeat_fraction: FiniteFloat | None = None
    hysteresis_mm: FiniteFloat | None = None


class PlanRegistration(RequestModel):
    """An inline CT-marker registration (as ``ppsr register`` takes), for the CT -> robot map."""

    fiducials_ct: Annotated[list[Point3], Field(min_length=MIN_FIDUCIALS, max_length=MAX_FIDUCIALS)]
    fiducials_marker: (
        Annotated[list[Point3], Field(min_length=MIN_FIDUCIALS, max_length=MAX_FIDUCIALS)] | None
    ) = None
    units: Units | None = None
    fre_threshold_mm: Annotated[float, Field(allow_inf_nan=False, gt=0.0, le=100.0)] | None = None
    fle_mm: Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=10.0)] | None = None
    joint_positions_rad: (
        Annotated[
            list[Annotated[float, Field(allow_inf_nan=False, ge=-10.0, le=10.0)]],
            Field(min_length=6, max_length=7),
        ]
        | None
    ) = None

    @model_validator(mode="after")
    def _check_bounds(self) -> PlanRegistration:
        _check_points_m(self.fiducials_ct, self.units or "m", "registration.fiducials_ct")
        _check_points_m(self.fiducials_marker, self.units or "m", "registration.fiducials_marker")
        return self


#: Fields of :class:`PlanCreate` that only a request (not a scenario) takes.
_PLAN_REQUEST_ONLY = (
    "registration_id",
    "registration",
    "T_robot_ct",
    "frame",
    "scans",
    "units",
    "trigger_delay_s",
    "insertion_cycles",
    "blend_s",
)


class PlanCreate(RequestModel):
    """Body of ``POST /plans``: a built-in scenario, or two CT scans and their frame.

    Either ``{"scenario": "paper" | "clinical"}`` with optional overrides ``cycles``,
    ``standoff_m``, ``control_rate_hz``, ``breathing`` (and ``name``, the record's name), or a
    plan request document exactly as ``ppsr plan FILE.json`` takes (``scans``, ``units``,
    ``breathing``, ``cycles``, ...) whose frame is given by exactly one of ``registration_id``
    (a stored registration), ``registration`` (inline), ``T_robot_ct`` (4x4, metres) or
    ``"frame": "robot"``. Inputs the planner refuses (odd cycles, unreachable targets, depth
    beyond the stroke) give 422 with ``{code, message, details}``.
    """

    scenario: Literal["paper", "clinical"] | None = None
    registration_id: Annotated[str, Field(min_length=1, max_length=64)] | None = None
    registration: PlanRegistration | None = None
    T_robot_ct: Matrix4 | None = None
    """CT -> robot transform, row-major 4x4, translation in metres."""
    frame: Literal["robot"] | None = None
    """``"robot"``: the scans are already in the robot frame."""
    scans: PlanScans | None = None
    units: Units | None = None
    """Unit of the scan coordinates (default ``"m"``)."""
    breathing: PlanBreathing | None = None
    cycles: int | None = None
    """n: the plan lasts n breathing periods; even and >= 2."""
    standoff_m: FiniteFloat | None = None
    control_rate_hz: FiniteFloat | None = None
    trigger_delay_s: FiniteFloat | None = None
    insertion_cycles: FiniteFloat | None = None
    blend_s: FiniteFloat | None = None
    name: Annotated[str, Field(min_length=1, max_length=100)] | None = None

    @model_validator(mode="after")
    def _check_form(self) -> PlanCreate:
        if self.scenario is not None:
            extra = [k for k in _PLAN_REQUEST_ONLY if getattr(self, k) is not None]
            if extra:
                raise ValueError(
                    "with a scenario only cycles, standoff_m, control_rate_hz, breathing and "
                    f"name may be given; got {', '.join(extra)}"
                )
            return self
        if self.scans is None:
            raise ValueError('give either "scenario" or "scans" (expiration and inhalation)')
        frames = [k for k in ("registration_id", "registration", "T_robot_ct", "frame")]
        given = [k for k in frames if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(
                "give exactly one of registration_id, registration, T_robot_ct or "
                f'"frame": "robot" with the scans; got {", ".join(given) or "none"}'
            )
        units = self.units or "m"
        for phase in ("expiration", "inhalation"):
            for key in ("focus", "skin_marker"):
                point = getattr(getattr(self.scans, phase), key)
                _check_points_m([point], units, f"scans.{phase}.{key}", indexed=False)
        return self


class PlanPublic(ResponseModel):
    """A stored plan: its record fields, the source it is rebuilt from, and its summary."""

    id: str
    created_at: str
    actor: str
    name: str
    """Record name (``"demo"`` for the plan ``ppsr serve --demo`` creates)."""
    registration_id: str | None
    source: dict[str, Any]
    """The document the plan is rebuilt from after a restart (``server/plans.py``)."""
    summary: dict[str, Any]
    """Exactly what ``ppsr plan --json`` prints for the same inputs: timing, robot-frame
    points, ``feasible`` and the ``feasibility`` report, insertion timing, ..."""

    @classmethod
    def from_record(cls, record: PlanRecord) -> PlanPublic:
        return cls(
            id=record.id,
            created_at=record.created_at,
            actor=record.actor,
            name=record.name,
            registration_id=record.registration_id,
            source=record.spec,
            summary=record.summary,
        )


class PlanPage(ResponseModel):
    """Plans, newest first."""

    items: list[PlanPublic]
    total: int
    limit: int
    offset: int

    @classmethod
    def from_page(cls, page: Page[PlanRecord]) -> PlanPage:
        return cls(**_page_fields(page, PlanPublic.from_record))


class PlanTrajectory(ResponseModel):
    """Time-sampled desired trajectories: every ``stride``-th control sample, the last one
    always included. Robot frame, SI. M = ``n_points``."""

    plan_id: str
    stride: int
    n_points: int
    n_samples: int
    """Control samples of the whole plan."""
    duration_s: float
    t_s: list[float]
    """(M,) planning-clock instants [s]; 0 = trigger (end of inhalation)."""
    q_d: list[list[float]]
    """(M, 7): six arm joints [rad] and the carriage position [m]."""
    qd_d: list[list[float]]
    """(M, 7) their time derivatives."""
    p_d: list[float]
    """(M,) planned carriage position [m] (0 = tip at the guide exit)."""
    tip_d: list[list[float]]
    """(M, 3) planned needle tip [m]."""
    skin_marker: list[list[float]]
    """(M, 3) skin marker M2 [m]."""
    focus: list[list[float]]
    """(M, 3) focus (lesion) [m]."""


# --- puncture inputs: synchronizer, breathing trace ---------------------------------------

SynchronizerName = Literal["adaptive", "fixed"]
"""The puncture's synchronizer (``ppsr_core.control.simulation.SYNCHRONIZERS``, checked by a
test): ``adaptive`` (default) or ``fixed`` (the paper's baseline)."""
BreathingName = Literal["regular", "irregular", "trace"]
"""Breathing of the patient during the puncture (``ppsr_core.control.simulation.BREATHING_KINDS``,
checked by a test)."""

#: Most samples per array of a ``breathing_trace`` (``ppsr_core.physiology.trace``'s limit,
#: checked by a test; refused here so a huge body stops at validation).
MAX_TRACE_SAMPLES = 200_000
#: Bound on a trace value here (|x| < 1e6 s or mm); the core refuses implausible ones.
_MAX_TRACE_VALUE = 1.0e6

TraceFloat = Annotated[float, Field(allow_inf_nan=False, gt=-_MAX_TRACE_VALUE, lt=_MAX_TRACE_VALUE)]
TraceArray = Annotated[list[TraceFloat], Field(min_length=2, max_length=MAX_TRACE_SAMPLES)]


class BreathingTraceCreate(RequestModel):
    """A recorded breathing trace: skin displacement along the breathing axis over time (what
    ``ppsr simulate --breathing-trace FILE.csv`` reads from a ``t_s,displacement_mm`` CSV).

    Both arrays have the same length (at most :data:`MAX_TRACE_SAMPLES`); ``t_s`` strictly
    increasing [s]. The core (``BreathingTrace.from_arrays``) refuses a trace that is too
    short, flat, has too few breaths or implausible values (422 ``invalid_input`` naming
    the problem).
    """

    t_s: TraceArray
    displacement_mm: TraceArray

    @model_validator(mode="after")
    def _check_lengths(self) -> BreathingTraceCreate:
        if len(self.t_s) != len(self.displacement_mm):
            raise ValueError(
                f"breathing_trace.t_s has {len(self.t_s)} samples but "
                f"breathing_trace.displacement_mm has {len(self.displacement_mm)}; "
                "they must have the same length"
            )
        return self


class _PunctureInputs(RequestModel):
    """The fields that choose the patient and the synchronizer of a puncture (shared by
    :class:`SimulationCreate` and :class:`SupervisionStart`)."""

    breathing: BreathingName | None = None
    """``regular``: the plan's breathing model; ``irregular``: seeded cycle-to-cycle variation;
    ``trace``: the recorded ``breathing_trace`` (implied when one is given). Default: ``trace``
    with a ``breathing_trace``, else ``regular``."""
    breathing_trace: BreathingTraceCreate | None = None
    """A recorded breathing trace replayed during the puncture (implies ``breathing: trace``)."""
    synchronizer: SynchronizerName = "adaptive"
    """``adaptive`` (default) or ``fixed`` (the paper's baseline)."""

    @model_validator(mode="after")
    def _resolve_breathing(self) -> _PunctureInputs:
        if self.breathing_trace is not None:
            if self.breathing not in (None, "trace"):
                raise ValueError(
                    f"breathing {self.breathing!r} cannot be combined with breathing_trace "
                    '(a trace means breathing "trace")'
                )
            self.breathing = "trace"
        elif self.breathing == "trace":
            raise ValueError('breathing "trace" needs a breathing_trace')
        elif self.breathing is None:
            self.breathing = "regular"
        return self

    def trace(self) -> Any:
        """The ``BreathingTrace`` of ``breathing_trace`` (None without one).

        Raises:
            BreathingTraceError: The core refuses the trace (422, ``details.field`` =
                ``breathing_trace``).
        """
        if self.breathing_trace is None:
            return None
        from server.traces import trace_from_arrays

        return trace_from_arrays(self.breathing_trace.t_s, self.breathing_trace.displacement_mm)


# --- simulations --------------------------------------------------------------------------

#: Bounds of ``iterations`` in ``POST /plans/{id}/simulations``.
MIN_SIM_ITERATIONS, MAX_SIM_ITERATIONS = 1, 200

GainValue = FiniteFloat | Annotated[list[FiniteFloat], Field(min_length=1, max_length=6)]
"""A gain: a number, or one value per arm joint (6)."""


class SimulationCreate(_PunctureInputs):
    """Body of ``POST /plans/{id}/simulations``: learn the plan by dual-channel ILC, then run the
    synchronized puncture, headless (as ``ppsr simulate``).

    ``gains``: overrides of the paper defaults by name (``arm_kp``, ``actuator_kp``,
    ``arm_ilc_kp``, ...; see ``Gains.limits()``); unknown names or out-of-range values give 422.
    ``breathing``: ``"regular"`` (the plan's model), ``"irregular"`` (seeded period and
    depth variation, drift) or ``"trace"`` (the recorded ``breathing_trace``) during the
    puncture. ``synchronizer``: ``"adaptive"`` (default) or ``"fixed"``. ``seed``: of the
    irregular breathing and the sensor noise. The stored ``request`` keeps a summary of the
    trace (``server.traces.trace_summary``), not its samples.
    """

    iterations: Annotated[int, Field(ge=MIN_SIM_ITERATIONS, le=MAX_SIM_ITERATIONS)] = 20
    gains: Annotated[dict[str, GainValue], Field(max_length=32)] | None = None
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = 0


class SimulationProgress(ResponseModel):
    """Learning progress: ``iteration`` of ``iterations`` finished."""

    iteration: int
    iterations: int


class SimulationPublic(ResponseModel):
    """A simulation run.

    ``status``: ``queued`` -> ``running`` -> ``done`` | ``failed`` | ``cancelled``.
    ``iterations``: the per-iteration errors so far (``ppsr simulate --json`` records:
    ``iteration``, ``joint_error_max_rad`` (6), ``joint_error_rms_rad`` (6),
    ``actuator_error_max_mm``, ``tip_error_max_mm``, ...). When done, ``final`` and
    ``result`` (the whole ``ppsr simulate --json`` object, whose ``iterations`` equal the
    ones here). When failed: ``error`` (``{code, message, details}``; a divergence carries
    ``details.history``; ``interrupted`` when the server stopped or restarted mid-run,
    ``worker_died`` when the worker process died).
    """

    id: str
    plan_id: str
    status: Literal["queued", "running", "done", "failed", "cancelled"]
    progress: SimulationProgress
    request: dict[str, Any]
    iterations: list[dict[str, Any]]
    final: dict[str, Any] | None = None
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    actor: str
    created_at: str
    updated_at: str
    started_at: str | None
    finished_at: str | None

    @classmethod
    def from_record(cls, record: SimulationRecord) -> SimulationPublic:
        result = record.result
        final = result.get("final") if isinstance(result, dict) else None
        return cls(
            id=record.id,
            plan_id=record.plan_id,
            status=record.status,
            progress=SimulationProgress(
                iteration=record.progress_done, iterations=record.progress_total
            ),
            request=record.request,
            iterations=record.iterations,
            final=final if isinstance(final, dict) else None,
            result=result,
            error=record.error,
            actor=record.actor,
            created_at=record.created_at,
            updated_at=record.updated_at,
            started_at=record.started_at,
            finished_at=record.finished_at,
        )


class SimulationPage(ResponseModel):
    """Simulation runs, newest first."""

    items: list[SimulationPublic]
    total: int
    limit: int
    offset: int

    @classmethod
    def from_page(cls, page: Page[SimulationRecord]) -> SimulationPage:
        return cls(**_page_fields(page, SimulationPublic.from_record))


# --- supervision --------------------------------------------------------------------------

#: The workphases of the supervision session (``server.supervision.Workphase``).
WorkphaseName = Literal[
    "idle",
    "learning",
    "armed",
    "waiting_trigger",
    "inserting",
    "holding",
    "retracting",
    "aborted",
    "done",
    "deferred",
    "fault",
]

GainValue = Annotated[float, Field(allow_inf_nan=False, ge=-1.0e9, le=1.0e9)]
"""One gain value (the exact range of each gain is checked by ``Gains.replace``)."""
GainVector = Annotated[list[GainValue], Field(min_length=1, max_length=6)]


def _gain_fields() -> dict[str, Any]:
    from ppsr_core.control.gains import Gains

    fields: dict[str, Any] = {}
    for name, lim in Gains.limits().items():
        bounds = {"ge": lim["min"], "le": lim["max"], "allow_inf_nan": False}
        desc = (
            f"[{lim['unit']}] in [{lim['min']:g}, {lim['max']:g}]"
            + (f"; {lim['length']} values or one for all" if lim["length"] else "")
            + f"; applies {'live' if lim['applies'] == 'live' else 'from the next iteration'}"
        )
        number: type = int if lim["integer"] else float
        scalar = Annotated[number, Field(**bounds)]
        if lim["length"]:
            vector = Annotated[
                list[Annotated[float, Field(**bounds)]],
                Field(min_length=lim["length"], max_length=lim["length"]),
            ]
            annotation: Any = scalar | vector | None
        else:
            annotation = scalar | None
        fields[name] = (annotation, Field(default=None, description=desc))
    return fields


def _gains_patch_model() -> type[RequestModel]:
    from pydantic import create_model

    model = create_model(
        "GainsPatch",
        __base__=RequestModel,
        __doc__=(
            "Gains to change, by name (``Gains.limits()``); unknown names and out-of-range "
            "values are refused (422). Feedback gains (arm_kp, arm_kd, actuator_kp, "
            "actuator_kd) apply live; the learning gains from the next iteration."
        ),
        **_gain_fields(),
    )
    return model


GainsPatch = _gains_patch_model()


class SupervisionStart(_PunctureInputs):
    """``POST /supervision/start``: learn over a stored plan, then run the synchronized
    puncture paced to wall-clock time (``speed`` 2 = twice real time). ``breathing``,
    ``breathing_trace`` and ``synchronizer`` as in ``POST /plans/{id}/simulations``."""

    plan_id: Annotated[str, Field(min_length=1, max_length=64)]
    iterations: Annotated[int, Field(ge=1, le=200)] = 20
    speed: Annotated[float, Field(allow_inf_nan=False, ge=0.1, le=20.0)] = 1.0
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = 0
    gains: dict[str, GainValue | GainVector] | None = Field(default=None, max_length=32)
    """Gain overrides for this run and the next ones (validated by ``Gains.replace``)."""


class SupervisionStartPublic(ResponseModel):
    """What ``start`` did."""

    action: Literal["start"]
    run_id: str
    plan_id: str
    from_: WorkphaseName = Field(alias="from")
    to: WorkphaseName
    iterations: int
    speed: float
    breathing: BreathingName
    seed: int
    synchronizer: SynchronizerName | None = None
    breathing_trace: dict[str, Any] | None = None
    """Summary of the trace (``n_samples``, ``duration_s``, ``sha256``, ...) when one is used."""
    plan_feasible: bool
    """False when the plan failed a feasibility check (the run's interlocks still apply)."""
    message: str

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class SupervisionAbortPublic(ResponseModel):
    """What ``abort`` did: ``cancel_learning``, ``retract`` (the needle goes back to zero depth
    while the arm tracks the skin marker) or ``none`` (nothing to abort; harmless)."""

    action: Literal["cancel_learning", "retract", "none"]
    from_: WorkphaseName = Field(alias="from")
    to: WorkphaseName
    """The workphase once the run acted on the abort (``retracting`` or ``aborted``)."""
    run_id: str | None
    message: str
    ack_ms: float
    """From the request to the run acting on it [ms]."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class GainsUpdatePublic(ResponseModel):
    """The gains after a ``PATCH /supervision/gains`` and when the changed ones apply."""

    gains: dict[str, Any]
    applied_live: list[str]
    """Feedback gains: read at the next control step of a puncture (while learning: from the
    next iteration, which runs with one set)."""
    from_next_iteration: list[str]
    """Learning gains: from the next ILC update."""
    workphase: WorkphaseName
    message: str


class GainsPublic(ResponseModel):
    """The current gains and the range of each (``Gains.limits()``)."""

    gains: dict[str, Any]
    limits: dict[str, dict[str, Any]]


class LateTickPublic(ResponseModel):
    """One late tick's time, or the sum over the late ticks, from the controller thread's own
    scheduler accounting (``server/supervision/ticktime.py``) [ms]: the tick's busy window
    (``woke_late_ms + compute_ms``, less ``slept_ms``: an abort's deliberate hand-off) is
    ``ran_ms`` on a CPU, ``queued_ms`` runnable waiting for one, and ``other_ms`` neither
    (blocked in the kernel, or the virtual CPU not running: the hypervisor's steal). Fault and
    switch counts are plain numbers."""

    late_ms: float
    woke_late_ms: float
    compute_ms: float
    slept_ms: float = 0.0
    ran_ms: float
    queued_ms: float
    other_ms: float
    minor_faults: float | None = None
    major_faults: float | None = None
    voluntary_switches: float | None = None
    involuntary_switches: float | None = None


class LateTicksPublic(ResponseModel):
    """Where the paced puncture's late ticks lost their time (Linux only: elsewhere count 0)."""

    count: int
    """Late ticks with a breakdown (since the controller started)."""
    worst: LateTickPublic | None
    total: LateTickPublic | None
    """Summed over those ticks."""


class OperatorPublic(ResponseModel):
    """The operator process: the abort and the stream served apart from the REST API
    (``server/supervision/operator.py``)."""

    url: str
    """Where it serves ``POST /api/v1/supervision/abort`` and ``WS /api/v1/supervision/stream``
    (the same tokens)."""
    pid: int | None = None
    ready: bool = False
    """It runs and has said so."""
    priority: str | None = None
    """What the OS gave it: its niceness (-10 where allowed) and its CPUs."""
    restarts: int = 0
    """Times the server started it again after it died."""
    aborts: int = 0
    """Aborts it took (each one also audited by the server, ``via: operator``)."""
    last_exit: str | None = None
    """How it last ended, if it did."""


class ControllerPublic(ResponseModel):
    """The controller process that runs learning and the paced puncture
    (``server.supervision.controller``)."""

    pid: int | None
    alive: bool
    ready: bool
    start_latency_ms: float | None
    """From the spawn to the controller's hello [ms]."""
    restarts: int
    priority: str | None
    """What the OS granted, e.g. ``SCHED_FIFO 10 during the puncture, nice -10 otherwise``."""
    realtime: bool
    """True when a puncture paced at speed <= 1 runs under ``SCHED_FIFO`` (faster than real
    time it stays at the ordinary policy: no deadline to keep)."""
    rt_priority: int | None
    nice: int | None
    cpu: int | None
    """The CPU the controller process keeps to, the server's threads kept off it
    (``server/cpus.py``); None: any CPU."""
    deadline_misses: int
    """Ticks of the paced puncture that finished after their deadline (since it started)."""
    ticks: int
    steps: int
    """1 kHz control steps of the paced puncture."""
    late_steps: int
    """Control steps done in late ticks."""
    late_step_fraction: float
    worst_late_ms: float
    late_ticks: LateTicksPublic | None = None
    """Where the late ticks' time went (None before the first puncture)."""
    dropped_frames: int
    """State frames the controller dropped because the server did not drain its pipe."""
    operator_dropped_frames: int = 0
    """State frames the controller dropped because the operator process's socket was full (the
    operator process not reading); workphase changes are kept, never dropped."""
    heartbeat_worst_gap_ms: float = 0.0
    """Longest interval between two of the server's heartbeats to this controller (written
    every 50 ms; the controller's dead-man trips past 200 ms in the puncture) [ms]."""
    last_fault: str | None
    """Why the controller last ended a run in fault or was lost, else None."""
    last_abort: dict[str, float] | None = None
    """The last abort's way from the REST handler to the first ``retracting`` stream frame:
    each stage in ms since the handler got the request (``command_written``,
    ``controller_seen``, ``acted``, ``produced``, ``written``, ``server_read``, ``published``,
    ``stream_woken``, ``ws_sent``), plus ``seen_asleep`` (1: the controller was waiting on the
    command pipe) and ``acted_t_s`` (the run's simulated time when it acted) [ms]."""


class SupervisionStatePublic(ResponseModel):
    """The supervision session now (``SessionState.to_dict(history=False)``; with
    ``?history=true`` the per-iteration records too). Robot frame, SI units."""

    seq: int
    t_s: float
    wall_time_s: float
    workphase: WorkphaseName
    plan_id: str | None
    run_id: str | None
    iteration: int
    iterations_total: int
    q: list[float]
    """6 arm joints [rad] + carriage [m]."""
    tip: list[float]
    skin_marker: list[float]
    focus: list[float]
    depth_m: float
    errors: dict[str, Any]
    """``tip_to_focus_mm``, ``actuator_error_mm``, ``tip_error_mm``, ``joint_error_rad``,
    ``m2_axis_error_mm``, ... (whatever is meaningful in the workphase)."""
    gains: dict[str, Any]
    reason: str | None
    message: str
    speed: float
    """Speed factor asked for."""
    realtime_factor: float | None = None
    """Simulated seconds per wall second achieved during the puncture (below ``speed`` when
    the machine cannot keep up); None before the puncture of the current run."""
    synchronizer: SynchronizerName | None = None
    """The synchronizer of the current/last run (None before any run)."""
    sync_state: str | None = None
    """The synchronizer's state during the puncture (e.g. locking, tracking), else None."""
    breathing_fraction: float | None = None
    """Where the patient is in the breathing cycle as the synchronizer estimates it, else None."""
    period_estimate_s: float | None = None
    """The synchronizer's estimate of the breathing period [s], else None."""
    breathing: str | None = None
    """The breathing of the current/last run (``regular``, ``irregular``, ``trace``)."""
    seed: int | None = None
    """The seed of the current/last run."""
    breathing_signal: dict[str, Any] | None = None
    """During the puncture, what the synchronizer acts on (bounded per frame):
    ``laser_t_s``/``laser_m`` (valid laser samples of the last 0.5 s, at most 64),
    ``peaks_t_s`` (latest wave peak times, at most 16), ``trigger_s``,
    ``needle_start_s``, ``insertion_end_s`` [s, m]; else None."""
    history_length: int | None = None
    last_record: dict[str, Any] | None = None
    history: list[dict[str, Any]] | None = None
    controller: ControllerPublic | None = None
    """The controller process (pid, priority, deadline misses)."""
    operator: OperatorPublic | None = None
    """The operator process, or None when the server runs none."""
