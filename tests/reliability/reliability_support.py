"""Route tables and constants shared by the reliability tests (imported by ``conftest.py``).

The route-driven tests are parametrized from the app itself: the OpenAPI operations and every
entry of ``app.routes``. The collection-time app is built with explicit Settings and never
started: building it opens nothing (the store opens in the lifespan).
"""

from __future__ import annotations

import functools
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI
from fastapi.routing import APIWebSocketRoute
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from starlette.routing import Mount, WebSocketRoute

from ppsr_core.marker import MARKER_BALLS_M
from ppsr_core.planning import PlanSpec
from server.config import Settings
from server.main import create_app

TOKEN = "reliability-operator-token-0123456789"
WRONG_TOKEN = "reliability-wrong-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

#: Routes that need no token: the health probe and the API documentation.
PUBLIC_PATHS = frozenset({"/api/v1/health", "/openapi.json", "/docs", "/docs/oauth2-redirect"})
MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_PARAM_RE = re.compile(r"\{([^}/]+)\}")


# --- route tables -------------------------------------------------------------------------


@dataclass(frozen=True)
class Operation:
    """One OpenAPI operation: ``method`` upper-case, ``path`` templated (``{plan_id}``)."""

    method: str
    path: str
    spec: dict[str, Any]

    @property
    def label(self) -> str:
        return f"{self.method} {self.path}"

    @property
    def path_params(self) -> list[str]:
        return _PARAM_RE.findall(self.path)

    @property
    def json_body_schema(self) -> dict[str, Any] | None:
        content = self.spec.get("requestBody", {}).get("content", {})
        media = content.get("application/json")
        return None if media is None else media.get("schema", {})


@dataclass(frozen=True)
class Route:
    """One entry of ``app.routes`` (mounts flattened to their prefix)."""

    kind: str  # "http" | "websocket" | "mount"
    method: str  # "GET", ... ; "WS" for websockets; "*" for mounts
    path: str

    @property
    def label(self) -> str:
        return f"{self.method} {self.path}"

    @property
    def public(self) -> bool:
        return self.path in PUBLIC_PATHS

    @property
    def is_api(self) -> bool:
        return self.path.startswith("/api/")

    def concrete_path(self) -> str:
        """The path with every ``{param}`` replaced by a plausible, unknown id."""
        return _PARAM_RE.sub("0" * 32, self.path)


def openapi_operations(app: FastAPI) -> list[Operation]:
    """Every operation of the app's OpenAPI document."""
    ops = []
    for path, item in app.openapi()["paths"].items():
        for method, spec in item.items():
            if method in {"get", "put", "post", "delete", "patch", "head", "options", "trace"}:
                ops.append(Operation(method.upper(), path, spec))
    return ops


def query_params(op: Operation, types: tuple[str, ...]) -> list[str]:
    """Names of the query parameters of ``op`` whose schema allows one of the JSON ``types``."""
    out = []
    for p in op.spec.get("parameters", []):
        schema = p.get("schema", {})
        allowed = {schema.get("type")} | {s.get("type") for s in schema.get("anyOf", [])}
        if p.get("in") == "query" and allowed & set(types):
            out.append(p["name"])
    return out


def _flat_routes(app: FastAPI) -> list[Any]:
    """``app.routes`` with included routers expanded (FastAPI >= 0.16x keeps them nested)."""
    try:
        from fastapi.routing import iter_route_contexts
    except ImportError:  # older FastAPI: include_router flattens the routes itself
        return list(app.routes)
    return list(iter_route_contexts(app.routes))


def app_routes(app: FastAPI) -> list[Route]:
    """Every route the app serves, OpenAPI-documented or not (viewer, websockets, docs)."""
    out: list[Route] = []
    for r in _flat_routes(app):
        original = getattr(r, "original_route", r)
        if isinstance(original, APIWebSocketRoute | WebSocketRoute):
            out.append(Route("websocket", "WS", r.path))
        elif isinstance(original, Mount):
            out.append(Route("mount", "*", r.path))
        elif getattr(r, "methods", None):
            for m in sorted(r.methods):
                if m != "HEAD":
                    out.append(Route("http", m, r.path))
    return out


@functools.cache
def collection_app() -> FastAPI:
    """An app built for enumerating routes at collection time (never started)."""
    data_dir = Path(tempfile.gettempdir()) / "ppsr-reliability-collection-unused"
    return create_app(Settings(data_dir=data_dir, token=TOKEN, tokens={}, cors_origins=[]))


def headless_settings(**kw: Any) -> Settings:
    """Settings for an app whose viewer is irrelevant to the test (no Viser runtime to start
    and stop: several seconds saved per app)."""
    if "viewer" in Settings.model_fields:
        kw.setdefault("viewer", False)
    return Settings(**kw)


# --- good inputs that the bad-input tests perturb ----------------------------------------

MARKER = np.asarray(MARKER_BALLS_M, dtype=float)
"""The robot's marker M, (4, 3) [m], frame O_M."""


def rigid_poses() -> st.SearchStrategy[tuple[np.ndarray, np.ndarray]]:
    """A random rotation (3, 3) and translation (3,) [m] within half a metre."""
    quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
        lambda q: np.linalg.norm(q) > 0.1
    )
    shifts = st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3)
    return st.tuples(quats, shifts).map(
        lambda qs: (Rotation.from_quat(qs[0]).as_matrix(), np.asarray(qs[1]))
    )


@st.composite
def marker_in_ct_mm(draw) -> np.ndarray:
    """The real marker's balls as a CT would report them: moved rigidly, shuffled, in mm."""
    rot, shift = draw(rigid_poses())
    order = draw(st.permutations(range(4)))
    return ((MARKER @ rot.T + shift) * 1000.0)[list(order)]


def robot_request(**overrides: Any) -> dict[str, Any]:
    """The paper scenario's points as a ``"frame": "robot"`` plan request (valid)."""
    paper = PlanSpec.scenario("paper").points
    doc: dict[str, Any] = {
        "frame": "robot",
        "scans": {
            phase: {
                "focus": list(map(float, getattr(paper, f"focus_{phase}"))),
                "skin_marker": list(map(float, getattr(paper, f"skin_marker_{phase}"))),
            }
            for phase in ("expiration", "inhalation")
        },
    }
    doc.update(overrides)
    return doc


POINT_FIELDS = [(p, k) for p in ("expiration", "inhalation") for k in ("focus", "skin_marker")]
