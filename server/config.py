"""Server settings: one :class:`Settings`, read from ``PPSR_*`` environment variables.

Built only by :func:`server.main.create_app` callers and the ``ppsr serve`` CLI, never at import
time. Keyword arguments override the environment (the CLI passes its flags that way).

Safety rules enforced at construction (a :class:`pydantic.ValidationError` otherwise):

- ``environment="production"`` refuses a missing ``PPSR_TOKEN``;
- a non-loopback ``host`` refuses a missing ``PPSR_TOKEN`` in every environment (a generated
  token printed on a console is fine for a local session, not for a listening network socket);
- a non-loopback ``igtl_host`` (the OpenIGTLink bridge, no authentication) needs
  ``igtl_allow_remote``.

Without ``PPSR_TOKEN`` a token is generated (``secrets.token_urlsafe(32)``);
:attr:`Settings.token_generated` then says so, and the CLI prints it once.
"""

from __future__ import annotations

import ipaddress
import re
import secrets
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, PrivateAttr, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from server.cpus import ControllerCpu

#: Name under which the main token (``PPSR_TOKEN`` or the generated one) appears in the audit log.
DEFAULT_TOKEN_NAME = "operator"

_TOKEN_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_MIN_SECRET_CHARS = 8


def is_loopback_host(host: str) -> bool:
    """True for ``localhost`` and addresses in 127.0.0.0/8 or ``::1``."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def parse_named_tokens(text: str) -> dict[str, SecretStr]:
    """Parse ``"alice:secret1,bob:secret2"`` into ``{"alice": SecretStr("secret1"), ...}``.

    Raises:
        ValueError: An entry without ``:``, an invalid or duplicate name, a short secret.
    """
    pairs: list[tuple[str, str]] = []
    for raw in text.split(","):
        entry = raw.strip()
        if not entry:
            continue
        name, sep, secret = entry.partition(":")
        if not sep:
            raise ValueError(f"token entry {name.strip()!r} must be written name:secret")
        pairs.append((name.strip(), secret.strip()))
    return check_named_tokens(pairs)


def check_named_tokens(pairs: Iterable[tuple[str, str | SecretStr]]) -> dict[str, SecretStr]:
    """Validate ``(name, secret)`` pairs into a name -> secret dict.

    Raises:
        ValueError: An invalid, reserved or duplicate name, a secret shorter than 8 characters,
            or two names sharing one secret.
    """
    out: dict[str, SecretStr] = {}
    seen: set[str] = set()
    for name, secret in pairs:
        raw = secret.get_secret_value() if isinstance(secret, SecretStr) else str(secret)
        if not _TOKEN_NAME_RE.fullmatch(name):
            raise ValueError(f"token name {name!r} must be 1-64 characters of [A-Za-z0-9_.-]")
        if name == DEFAULT_TOKEN_NAME:
            raise ValueError(f"token name {DEFAULT_TOKEN_NAME!r} is reserved for PPSR_TOKEN")
        if name in out:
            raise ValueError(f"token name {name!r} appears twice")
        if len(raw) < _MIN_SECRET_CHARS:
            raise ValueError(f"the secret of token {name!r} is shorter than {_MIN_SECRET_CHARS}")
        if raw in seen:
            raise ValueError(f"token {name!r} has the same secret as another token")
        seen.add(raw)
        out[name] = SecretStr(raw)
    return out


class Settings(BaseSettings):
    """Every knob of the server, environment-overridable with the ``PPSR_`` prefix."""

    model_config = SettingsConfigDict(env_prefix="PPSR_", extra="ignore", frozen=True)

    host: str = "127.0.0.1"
    """Bind address. Loopback by default; anything else needs an explicit ``PPSR_TOKEN``."""
    port: int = Field(default=8000, ge=0, le=65535)
    """TCP port (0: let the OS pick one; the CLI prints the port it got)."""
    data_dir: Path = Path(".ppsr")
    """Directory of the SQLite store (created if missing)."""
    token: SecretStr | None = None
    """Main bearer token (name ``operator``). None: generated at start."""
    tokens: Annotated[dict[str, SecretStr], NoDecode] = Field(default_factory=dict)
    """Extra named tokens, ``PPSR_TOKENS="alice:secret1,bob:secret2"``."""
    environment: Literal["development", "production"] = "development"
    cors_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    """Allowed browser origins, comma-separated in ``PPSR_CORS_ORIGINS``. Empty: CORS off."""
    max_body_bytes: int = Field(default=1024 * 1024, ge=1024, le=64 * 1024 * 1024)
    """Largest accepted request body [bytes]; larger ones get 413."""
    max_trace_body_bytes: int = Field(default=16 * 1024 * 1024, ge=1024, le=64 * 1024 * 1024)
    """Largest body of the two routes that take a recorded breathing trace
    (``POST /plans/{id}/simulations``, ``POST /supervision/start``) [bytes]: a trace of
    200,000 samples per array at full float precision is about 10 MB of JSON."""
    max_ct_body_bytes: int = Field(default=1024**3, ge=1024, le=8 * 1024**3)
    """Largest zip of a CT series accepted by ``POST /ct-series`` [bytes] (a 512 x 512 x 300
    series is ~160 MB unpacked)."""
    stream_hz: float = Field(default=30.0, ge=1.0, le=200.0)
    """Frame rate of the supervision stream [Hz]."""
    viewer: bool = True
    """Serve the Viser dashboard at ``/viewer/`` (``PPSR_VIEWER=0`` turns it off)."""
    realtime: bool = True
    """Ask the OS for ``SCHED_FIFO`` for the controller process during the puncture, where it
    allows it (``PPSR_REALTIME=0`` / ``ppsr serve --no-realtime``: raised niceness only)."""
    controller_cpu: ControllerCpu = "auto"
    """The controller process's own CPU, the server's threads kept off it (``server/cpus.py``;
    ``PPSR_CONTROLLER_CPU`` / ``ppsr serve --controller-cpu``): a CPU number, ``auto`` (the
    last CPU, with two or more and ``realtime`` on) or ``none``. Applied by ``ppsr serve``."""
    hold_s: float = Field(default=1.0, ge=0.0, le=600.0, allow_inf_nan=False)
    """Dwell of the needle at the focus once a supervised insertion ends, before the run is
    done (the "holding" workphase) [s] (``PPSR_HOLD_S`` / ``ppsr serve --hold-s``): the time a
    biopsy or an ablation needs there."""
    plan_workers: int = Field(default=0, ge=0, le=16)
    """Background processes that build plans (:class:`~server.plans.PlanBuildPool`); 0: in the
    API process's request threads. ``ppsr serve`` uses 2 (``--plan-workers``)."""
    operator_port: int | None = Field(default=None, ge=0, le=65535)
    """Port of the operator process, which serves the abort and the stream apart from the
    REST API (``server/supervision/operator.py``; ``ppsr serve`` starts one on any free port
    unless ``--no-operator``); None: no operator process, 0: any free port."""
    igtl_port: int | None = Field(default=None, ge=0, le=65535)
    """OpenIGTLink port of the 3D Slicer bridge (``server/igtl/``); None: no bridge, 0: any."""
    igtl_host: str = "127.0.0.1"
    """Bind address of the OpenIGTLink bridge; anything but loopback needs ``igtl_allow_remote``
    (OpenIGTLink has no authentication)."""
    igtl_allow_remote: bool = False
    """Allow a non-loopback ``igtl_host``."""

    _token_generated: bool = PrivateAttr(default=False)

    @field_validator("tokens", mode="before")
    @classmethod
    def _parse_tokens(cls, value: object) -> object:
        if isinstance(value, str):
            return parse_named_tokens(value)
        if isinstance(value, Mapping):
            return check_named_tokens((str(k), v) for k, v in value.items())
        return value

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _parse_origins(cls, value: object) -> object:
        if isinstance(value, str):
            return [o.strip() for o in value.split(",") if o.strip()]
        return value

    @field_validator("cors_origins")
    @classmethod
    def _check_origins(cls, value: list[str]) -> list[str]:
        for origin in value:
            if origin != "*" and not re.fullmatch(r"https?://[^\s/]+", origin):
                raise ValueError(f"CORS origin {origin!r} must look like http(s)://host[:port]")
        return value

    @field_validator("controller_cpu", mode="before")
    @classmethod
    def _parse_controller_cpu(cls, value: object) -> object:
        text = value.strip().lower() if isinstance(value, str) else value
        if text in ("auto", "none"):
            return text
        if isinstance(text, str) and text.isdigit():
            return int(text)
        if isinstance(text, int) and not isinstance(text, bool) and text >= 0:
            return text
        raise ValueError(
            f"controller_cpu must be a CPU number >= 0, 'auto' or 'none', got {value!r}"
        )

    @field_validator("token")
    @classmethod
    def _check_token(cls, value: SecretStr | None) -> SecretStr | None:
        if value is not None and len(value.get_secret_value()) < _MIN_SECRET_CHARS:
            raise ValueError(f"PPSR_TOKEN must be at least {_MIN_SECRET_CHARS} characters")
        return value

    @model_validator(mode="after")
    def _check_safety_and_generate_token(self) -> Settings:
        if self.token is None:
            if self.environment == "production":
                raise ValueError("environment=production needs PPSR_TOKEN to be set")
            if not is_loopback_host(self.host):
                raise ValueError(
                    f"binding to non-loopback host {self.host!r} needs PPSR_TOKEN to be set"
                )
            # frozen model: bypass the frozen guard once, at construction.
            object.__setattr__(self, "token", SecretStr(secrets.token_urlsafe(32)))
            self._token_generated = True
        main = self.token.get_secret_value() if self.token is not None else ""
        for name, secret in self.tokens.items():
            if secret.get_secret_value() == main:
                raise ValueError(f"token {name!r} has the same secret as PPSR_TOKEN")
        if not self.igtl_allow_remote and not is_loopback_host(self.igtl_host):
            raise ValueError(
                f"the OpenIGTLink bridge has no authentication: binding it to {self.igtl_host!r} "
                "needs --igtl-allow-remote (PPSR_IGTL_ALLOW_REMOTE=1)"
            )
        if "*" in self.cors_origins and len(self.cors_origins) > 1:
            raise ValueError("CORS origin '*' cannot be combined with other origins")
        return self

    @property
    def token_generated(self) -> bool:
        """True when no ``PPSR_TOKEN`` was given and the main token was generated."""
        return self._token_generated

    def named_tokens(self) -> dict[str, SecretStr]:
        """All accepted tokens by name: ``operator`` first, then the ``PPSR_TOKENS`` ones."""
        if self.token is None:  # pragma: no cover - the model validator always sets it
            raise RuntimeError("Settings.token was not resolved")
        return {DEFAULT_TOKEN_NAME: self.token, **self.tokens}

    @property
    def db_path(self) -> Path:
        """The SQLite file inside :attr:`data_dir`."""
        return self.data_dir / "ppsr.sqlite3"
