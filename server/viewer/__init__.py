"""Viser supervision dashboard: the loopback Viser runtime, its safe proxy and the 3D scene.

Public names:

* :class:`ViewerRuntime` -- starts ``viser.ViserServer`` on loopback, hardened (share off,
  upstream key required).
* :func:`mount_viewer` / :class:`ViewerProxy` -- the ``/viewer/`` routes on the FastAPI app
  (token cookie, Origin check, websocket relay without share requests).
* :func:`fixed_token_check` -- a constant-time :data:`TokenCheck` for one token.
* :class:`SupervisionScene` / :class:`SceneFrame` -- the named 3D nodes and their per-frame
  update (node names documented in :mod:`server.viewer.scene`).

The dashboard itself, :class:`server.viewer.dashboard.Dashboard` (scene + the GUI widgets of
:mod:`server.viewer.widgets`, driven by ``server.supervision.SupervisionSession``), is imported from
its module: it pulls in the session and the control code, which the proxy does not need.
"""

from .proxy import (
    ANONYMOUS_TOKEN_NAME,
    BLOCKED_CLIENT_MESSAGES,
    DEFAULT_COOKIE_NAME,
    ProxyStats,
    TokenCheck,
    ViewerProxy,
    fixed_token_check,
    mount_viewer,
)
from .runtime import UPSTREAM_ACTOR_HEADER, UPSTREAM_KEY_HEADER, ViewerRuntime, ViewerStateError
from .scene import SceneFrame, SupervisionScene

__all__ = [
    "ANONYMOUS_TOKEN_NAME",
    "BLOCKED_CLIENT_MESSAGES",
    "DEFAULT_COOKIE_NAME",
    "UPSTREAM_ACTOR_HEADER",
    "UPSTREAM_KEY_HEADER",
    "ProxyStats",
    "SceneFrame",
    "SupervisionScene",
    "TokenCheck",
    "ViewerProxy",
    "ViewerRuntime",
    "ViewerStateError",
    "fixed_token_check",
    "mount_viewer",
]
