"""Bearer-token access: tokens resolve to a name (the audit log's ``actor``).

Every endpoint except ``GET /api/v1/health``, ``/openapi.json`` and ``/docs`` requires
``Authorization: Bearer <token>``. Comparison is constant-time: the presented token is hashed and
compared with :func:`hmac.compare_digest` against every known token's hash, without stopping at
the first match, so neither the length nor the position of a match leaks through timing.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Mapping

from fastapi import HTTPException, status
from pydantic import SecretStr

#: The header sent with every 401, as RFC 6750 asks.
WWW_AUTHENTICATE = {"WWW-Authenticate": "Bearer"}


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode("utf-8")).digest()


class TokenRegistry:
    """Known tokens by name; :meth:`resolve` maps a presented token to its name.

    Args:
        named_tokens: ``{name: secret}`` (``Settings.named_tokens()``).

    Raises:
        ValueError: Empty, or two names sharing one secret.
    """

    def __init__(self, named_tokens: Mapping[str, SecretStr | str]) -> None:
        if not named_tokens:
            raise ValueError("at least one token is needed")
        entries: list[tuple[bytes, str]] = []
        for name, secret in named_tokens.items():
            raw = secret.get_secret_value() if isinstance(secret, SecretStr) else secret
            if not raw:
                raise ValueError(f"token {name!r} is empty")
            digest = _digest(raw)
            if any(hmac.compare_digest(digest, d) for d, _ in entries):
                raise ValueError(f"token {name!r} has the same secret as another token")
            entries.append((digest, name))
        self._entries = tuple(entries)

    @property
    def names(self) -> tuple[str, ...]:
        """The token names, in the order given."""
        return tuple(name for _, name in self._entries)

    def resolve(self, token: str | None) -> str | None:
        """The name of ``token``, or None if it matches none (or is None/empty)."""
        if not token:
            return None
        presented = _digest(token)
        found: str | None = None
        for digest, name in self._entries:  # no early exit: constant work per call
            if hmac.compare_digest(presented, digest):
                found = name
        return found


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header value (scheme case-insensitive)."""
    if not authorization:
        return None
    scheme, _, token = authorization.strip().partition(" ")
    if scheme.lower() != "bearer":
        return None
    token = token.strip()
    return token or None


def unauthorized(message: str) -> HTTPException:
    """A 401 in the house error shape, with ``WWW-Authenticate: Bearer``."""
    return HTTPException(
        status_code=status.HTTP_401_UNAUTHORIZED,
        detail={"code": "unauthorized", "message": message, "details": {}},
        headers=WWW_AUTHENTICATE,
    )


def authenticate(registry: TokenRegistry, authorization: str | None) -> str:
    """The actor name for an ``Authorization`` header value.

    Raises:
        HTTPException: 401 when the header is missing, not Bearer, or the token is unknown.
    """
    token = bearer_token(authorization)
    if token is None:
        raise unauthorized("missing bearer token: send 'Authorization: Bearer <token>'")
    name = registry.resolve(token)
    if name is None:
        raise unauthorized("invalid bearer token")
    return name
