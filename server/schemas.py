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

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from server.store import AuditEntry, Page, RegistrationRecord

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


def _check_points_m(points: list[list[float]] | None, units: str, name: str) -> None:
    if points is None:
        return
    scale = _UNIT_SCALE_M[units]
    for i, point in enumerate(points):
        for value in point:
            if abs(value) * scale >= MAX_COORD_M:
                raise ValueError(
                    f"{name}[{i}] has a coordinate of {value} {units}; "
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
        return cls(
            items=[RegistrationPublic.from_record(r) for r in page.items],
            total=page.total,
            limit=page.limit,
            offset=page.offset,
        )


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
        return cls(
            items=[AuditEntryPublic.from_entry(e) for e in page.items],
            total=page.total,
            limit=page.limit,
            offset=page.offset,
        )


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
