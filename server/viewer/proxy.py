"""Serve the Viser client safely at ``/viewer/`` through the FastAPI app.

What Viser 1.1.1 does (read from its source): the static client is a single self-contained
``index.html`` served on the same port as the websocket; the client opens its websocket at the
page URL with the query string and any trailing ``/`` removed (page ``/viewer/`` ->
``ws://<host>/viewer``), offering the subprotocol ``viser-v<version>`` (Viser closes with 1002
on a version mismatch). A ``?websocket=<url>`` query parameter overrides that URL on the client.
Client -> server frames are msgpack maps whose ``"type"`` is the message class name; the share
tunnel is asked for with ``ShareUrlRequest`` (and closed with ``ShareUrlDisconnect``).

The proxy here:

* requires the access token: ``?token=`` on the first visit is checked, stored in an HttpOnly,
  SameSite=Strict cookie scoped to the viewer path, and the browser is redirected (303) to the
  same URL without the token; without a valid cookie every request gets a 401 page;
* checks ``Origin`` on the websocket (it must be the page's own origin, from ``Host``, or one of
  ``allowed_origins``) and the cookie, refusing others before the handshake completes (403);
* relays the websocket to Viser with the browser's ``viser-v*`` subprotocol, adding the
  runtime's upstream key, and drops ``ShareUrlRequest`` / ``ShareUrlDisconnect`` and any frame
  that is not a msgpack map with a string ``type``;
* sends ``Content-Security-Policy: connect-src`` limited to its own origin and removes a foreign
  ``?websocket=`` parameter, so a crafted link cannot point the dashboard at another server.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import contextlib
import hmac
import logging
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from urllib.parse import quote, urlencode, urlsplit

import httpx
import msgspec
import websockets
import websockets.asyncio.client
from fastapi import APIRouter, FastAPI, Request, Response, WebSocket
from fastapi.responses import HTMLResponse, RedirectResponse

from ppsr_core.errors import InvalidInputError

from .runtime import UPSTREAM_ACTOR_HEADER, UPSTREAM_KEY_HEADER, ViewerRuntime, ViewerStateError

__all__ = [
    "ANONYMOUS_TOKEN_NAME",
    "BLOCKED_CLIENT_MESSAGES",
    "DEFAULT_COOKIE_NAME",
    "ProxyStats",
    "TokenCheck",
    "ViewerProxy",
    "fixed_token_check",
    "mount_viewer",
]

_log = logging.getLogger(__name__)

#: ``token -> is it valid``; must not raise (an exception counts as invalid) and should compare
#: in constant time (see :func:`fixed_token_check`). A check may instead return the token's
#: name (a non-empty ``str``, e.g. ``TokenRegistry.resolve``) or None: the name is passed on to
#: the runtime (:meth:`ViewerRuntime.client_token_name`) so dashboard commands carry it as their
#: actor; a plain ``True`` is named :data:`ANONYMOUS_TOKEN_NAME`.
TokenCheck = Callable[[str], bool | str | None]

#: Token name used when the check answers ``True`` rather than a name.
ANONYMOUS_TOKEN_NAME = "token"

DEFAULT_COOKIE_NAME = "ppsr_viewer"

#: Client -> Viser message types the proxy never forwards (the public share tunnel).
BLOCKED_CLIENT_MESSAGES = frozenset({"ShareUrlRequest", "ShareUrlDisconnect"})

_MAX_TOKEN_CHARS = 512
_WS_MAX_BYTES = 50 * 1024 * 1024  # Viser's own limit.
_CLOSE_POLICY = 1008
_CLOSE_UNAVAILABLE = 1011
_SENDABLE_CLOSE = re.compile(r"^(100[0-3]|100[7-9]|101[01]|[34]\d{3})$")
_SAFE_HOST = re.compile(r"^[A-Za-z0-9.\-]+(:\d{1,5})?$|^\[[0-9A-Fa-f:.]+\](:\d{1,5})?$")

_SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cache-Control": "no-store",
}

_DENIED_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>PPSR viewer: access token required</title>
</head><body style="font-family:sans-serif;max-width:40em;margin:4em auto">
<h1>Access token required</h1>
<p>{reason}</p>
<p>Open the viewer with the access token printed by <code>ppsr serve</code>:
<code>{prefix}/?token=&lt;token&gt;</code>. The token is then kept in a cookie for this
browser and removed from the address bar.</p>
</body></html>
"""


def fixed_token_check(expected: str) -> TokenCheck:
    """A :data:`TokenCheck` accepting exactly ``expected`` (constant-time comparison).

    Raises:
        InvalidInputError: ``expected`` is empty.
    """
    if not isinstance(expected, str) or not expected:
        raise InvalidInputError("the viewer access token must be a non-empty string")
    expected_bytes = expected.encode()

    def check(token: str) -> bool:
        return hmac.compare_digest(token.encode(), expected_bytes)

    return check


def _normalise_origin(origin: str) -> str:
    parts = urlsplit(origin.strip().lower())
    if parts.scheme not in ("http", "https") or not parts.netloc or parts.path not in ("", "/"):
        raise InvalidInputError(
            f"allowed origin must look like 'https://host[:port]', got {origin!r}", origin=origin
        )
    if parts.query or parts.fragment or "@" in parts.netloc or "*" in parts.netloc:
        raise InvalidInputError(f"allowed origin must be a plain origin, got {origin!r}")
    return f"{parts.scheme}://{parts.netloc}"


class _TypeOnly(msgspec.Struct):
    """Just the ``type`` of a Viser client message (other fields are skipped, not built)."""

    type: str


_type_decoder = msgspec.msgpack.Decoder(_TypeOnly)


@dataclass
class ProxyStats:
    """Counters of what the proxy refused or dropped (read them in tests and ``/health``)."""

    denied_http: int = 0
    refused_websockets: int = 0
    dropped_share_requests: int = 0
    dropped_invalid_frames: int = 0
    relayed_client_frames: int = 0
    relayed_server_frames: int = 0


class ViewerProxy:
    """The ``/viewer`` routes: token gate, static-file proxy and websocket relay.

    Args:
        runtime: The running (or soon running) :class:`ViewerRuntime`.
        token_check: Validates an access token (see :data:`TokenCheck`).
        prefix: URL prefix, without trailing slash.
        allowed_origins: Further websocket origins accepted besides the page's own
            (``"https://dashboard.example"``; no wildcards).
        cookie_name: Name of the HttpOnly cookie carrying the token.

    Raises:
        InvalidInputError: A bad prefix or allowed origin.
    """

    def __init__(
        self,
        runtime: ViewerRuntime,
        token_check: TokenCheck,
        *,
        prefix: str = "/viewer",
        allowed_origins: Iterable[str] = (),
        cookie_name: str = DEFAULT_COOKIE_NAME,
    ) -> None:
        if not re.fullmatch(r"(/[A-Za-z0-9_\-]+)+", prefix):
            raise InvalidInputError(
                f"viewer prefix must look like '/viewer' (no trailing slash), got {prefix!r}"
            )
        if not re.fullmatch(r"[A-Za-z0-9_\-]+", cookie_name):
            raise InvalidInputError(f"bad cookie name {cookie_name!r}")
        if not callable(token_check):
            raise InvalidInputError("token_check must be callable: token -> bool")
        self.runtime = runtime
        self.prefix = prefix
        self.cookie_name = cookie_name
        self.allowed_origins = frozenset(_normalise_origin(o) for o in allowed_origins)
        self.stats = ProxyStats()
        self._token_check = token_check

    # --- routes ------------------------------------------------------------------------------

    def router(self) -> APIRouter:
        """An APIRouter with the viewer routes (hidden from the OpenAPI schema)."""
        router = APIRouter(include_in_schema=False)
        router.add_api_route(self.prefix, self._bare_prefix, methods=["GET", "HEAD"])
        router.add_api_route(self.prefix + "/{path:path}", self._http, methods=["GET", "HEAD"])
        router.add_api_websocket_route(self.prefix, self._websocket)
        router.add_api_websocket_route(self.prefix + "/{path:path}", self._websocket)
        return router

    async def _bare_prefix(self, request: Request) -> Response:
        query = request.url.query
        return self._secure(
            RedirectResponse(self.prefix + "/" + ("?" + query if query else ""), status_code=307)
        )

    async def _http(self, request: Request, path: str) -> Response:
        query_token = request.query_params.get("token")
        if query_token is not None:
            if not self._valid(query_token):
                return self._denied("The access token in the address is not valid.")
            redirect = RedirectResponse(self._clean_url(request), status_code=303)
            redirect.set_cookie(
                self.cookie_name,
                _encode_cookie(query_token),
                httponly=True,
                samesite="strict",
                secure=request.url.scheme == "https",
                path=self.prefix,
            )
            return self._secure(redirect)

        token = _decode_cookie(request.cookies.get(self.cookie_name))
        if token is None or not self._valid(token):
            reason = (
                "No access token was given."
                if token is None
                else "The stored access token is no longer valid."
            )
            denied = self._denied(reason)
            if self.cookie_name in request.cookies:
                denied.delete_cookie(self.cookie_name, path=self.prefix)
            return denied

        own_ws = self._own_ws_url(request.url.scheme, request.headers.get("host", ""))
        foreign = [v for v in request.query_params.getlist("websocket") if v != own_ws]
        if foreign:
            _log.warning("viewer: removed a foreign ?websocket= parameter")
            return self._secure(RedirectResponse(self._clean_url(request), status_code=303))

        segments = path.split("/")
        if any(s == ".." for s in segments) or "\\" in path or "\x00" in path:
            return self._secure(Response("not found", status_code=404, media_type="text/plain"))
        return await self._forward_http(request, path)

    async def _forward_http(self, request: Request, path: str) -> Response:
        accept_gzip = "gzip" in request.headers.get("accept-encoding", "")
        try:
            base_url = self.runtime.http_url
        except ViewerStateError:
            return self._unavailable()
        headers = {"Accept-Encoding": "gzip" if accept_gzip else "identity"}
        try:
            async with httpx.AsyncClient(base_url=base_url, trust_env=False, timeout=10.0) as hc:
                upstream = await hc.send(
                    hc.build_request("GET", "/" + quote(path, safe="/"), headers=headers),
                    stream=True,
                )
                try:
                    body = b"".join([chunk async for chunk in upstream.aiter_raw()])
                finally:
                    await upstream.aclose()
        except httpx.HTTPError as exc:
            _log.warning("viewer: backend HTTP request failed: %s", exc)
            return self._unavailable()

        out_headers = {"Vary": "Accept-Encoding"}
        encoding = upstream.headers.get("content-encoding", "identity")
        if encoding != "identity":
            out_headers["Content-Encoding"] = encoding
        response = Response(
            content=body,
            status_code=upstream.status_code,
            headers=out_headers,
            media_type=upstream.headers.get("content-type", "application/octet-stream"),
        )
        return self._secure(response, request)

    async def _websocket(self, websocket: WebSocket, path: str = "") -> None:
        if not self._origin_allowed(websocket):
            self.stats.refused_websockets += 1
            _log.warning(
                "viewer: refused websocket from origin %r", websocket.headers.get("origin")
            )
            await websocket.close(_CLOSE_POLICY)
            return
        token = _decode_cookie(websocket.cookies.get(self.cookie_name))
        token_name = None if token is None else self._token_name(token)
        if token_name is None:
            self.stats.refused_websockets += 1
            _log.warning("viewer: refused websocket without a valid token cookie")
            await websocket.close(_CLOSE_POLICY)
            return

        offered = [p for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
        try:
            upstream = await websockets.asyncio.client.connect(
                self.runtime.ws_url,
                subprotocols=[websockets.Subprotocol(p) for p in offered] or None,
                additional_headers={
                    UPSTREAM_KEY_HEADER: self.runtime.upstream_key,
                    UPSTREAM_ACTOR_HEADER: quote(token_name, safe=""),
                },
                compression=None,
                max_size=_WS_MAX_BYTES,
                proxy=None,
                user_agent_header=None,
                open_timeout=5.0,
            )
        except (OSError, TimeoutError, websockets.InvalidHandshake, ViewerStateError) as exc:
            _log.warning("viewer: backend websocket unavailable: %s", exc)
            await websocket.close(_CLOSE_UNAVAILABLE)
            return

        await websocket.accept(subprotocol=upstream.subprotocol)
        await self._relay(websocket, upstream)

    async def _relay(
        self, websocket: WebSocket, upstream: websockets.asyncio.client.ClientConnection
    ) -> None:
        async def client_to_upstream() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                if data is None or not self._forwardable(data):
                    continue
                await upstream.send(data)
                self.stats.relayed_client_frames += 1

        async def upstream_to_client() -> None:
            async for data in upstream:
                if isinstance(data, bytes):
                    await websocket.send_bytes(data)
                else:
                    await websocket.send_text(data)
                self.stats.relayed_server_frames += 1

        tasks = [
            asyncio.create_task(client_to_upstream()),
            asyncio.create_task(upstream_to_client()),
        ]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await upstream.close()
            code = upstream.close_code
            reason = upstream.close_reason or ""
            if code is None or not _SENDABLE_CLOSE.match(str(code)):
                code = 1000
            with contextlib.suppress(Exception):  # The browser may be gone already.
                await websocket.close(code, reason)

    # --- checks ------------------------------------------------------------------------------

    def _valid(self, token: str) -> bool:
        return self._token_name(token) is not None

    def _token_name(self, token: str) -> str | None:
        """The token's name if it is valid (see :data:`TokenCheck`), else None."""
        if not token or len(token) > _MAX_TOKEN_CHARS:
            return None
        try:
            verdict = self._token_check(token)
        except Exception:  # Fail closed: a broken check never lets anyone in.
            _log.exception("viewer: token check raised")
            return None
        if isinstance(verdict, str):
            return verdict or None
        return ANONYMOUS_TOKEN_NAME if verdict else None

    def _origin_allowed(self, websocket: WebSocket) -> bool:
        origin = websocket.headers.get("origin")
        if not origin:
            return False
        origin = origin.strip().lower()
        if origin in self.allowed_origins:
            return True
        host = websocket.headers.get("host", "").lower()
        scheme = "https" if websocket.url.scheme == "wss" else "http"
        return bool(host) and hmac.compare_digest(origin, f"{scheme}://{host}")

    def _forwardable(self, data: bytes) -> bool:
        try:
            message_type = _type_decoder.decode(data).type
        except (msgspec.DecodeError, msgspec.ValidationError):
            self.stats.dropped_invalid_frames += 1
            return False
        if message_type in BLOCKED_CLIENT_MESSAGES:
            self.stats.dropped_share_requests += 1
            _log.warning("viewer: dropped a %s from a browser", message_type)
            return False
        return True

    # --- responses ---------------------------------------------------------------------------

    def _own_ws_url(self, scheme: str, host: str) -> str:
        return f"{'wss' if scheme == 'https' else 'ws'}://{host}{self.prefix}"

    def _clean_url(self, request: Request) -> str:
        own_ws = self._own_ws_url(request.url.scheme, request.headers.get("host", ""))
        kept = [
            (k, v)
            for k, v in request.query_params.multi_items()
            if k != "token" and not (k == "websocket" and v != own_ws)
        ]
        path = request.url.path  # Starts with the prefix: never an off-site redirect.
        return path + ("?" + urlencode(kept) if kept else "")

    def _secure(self, response: Response, request: Request | None = None) -> Response:
        for name, value in _SECURITY_HEADERS.items():
            response.headers[name] = value
        connect = ["'self'", "data:", "blob:"]
        host = request.headers.get("host", "") if request is not None else ""
        if _SAFE_HOST.match(host):
            connect += [f"ws://{host}", f"wss://{host}"]
        response.headers["Content-Security-Policy"] = (
            f"connect-src {' '.join(connect)}; frame-ancestors 'none'; base-uri 'none'; "
            "object-src 'none'; form-action 'none'"
        )
        return response

    def _denied(self, reason: str) -> Response:
        self.stats.denied_http += 1
        page = _DENIED_PAGE.format(reason=reason, prefix=self.prefix)
        response = HTMLResponse(page, status_code=401)
        response.headers["WWW-Authenticate"] = 'Cookie realm="ppsr-viewer"'
        return self._secure(response)

    def _unavailable(self) -> Response:
        return self._secure(
            Response("viewer backend unavailable", status_code=502, media_type="text/plain")
        )


def _encode_cookie(token: str) -> str:
    return base64.urlsafe_b64encode(token.encode()).decode("ascii")


def _decode_cookie(value: str | None) -> str | None:
    if not value or len(value) > 2 * _MAX_TOKEN_CHARS:
        return None
    try:
        return base64.urlsafe_b64decode(value.encode("ascii")).decode()
    except (binascii.Error, UnicodeError, ValueError):
        return None


def mount_viewer(
    app: FastAPI,
    runtime: ViewerRuntime,
    token_check: TokenCheck,
    *,
    prefix: str = "/viewer",
    allowed_origins: Iterable[str] = (),
    cookie_name: str = DEFAULT_COOKIE_NAME,
) -> ViewerProxy:
    """Mount the viewer routes on ``app`` and return the :class:`ViewerProxy` (for its stats).

    The runtime may be started after mounting; until then the routes answer 502.

    Args:
        app: The main FastAPI app.
        runtime: The Viser runtime to expose.
        token_check: Validates the access token (see :data:`TokenCheck`).
        prefix: URL prefix of the viewer (default ``/viewer``).
        allowed_origins: Extra websocket origins accepted besides the page's own.
        cookie_name: Name of the HttpOnly token cookie.
    """
    proxy = ViewerProxy(
        runtime,
        token_check,
        prefix=prefix,
        allowed_origins=allowed_origins,
        cookie_name=cookie_name,
    )
    app.include_router(proxy.router())
    return proxy
