"""Access: bearer tokens (names for the audit log), public routes, settings safety rules, CORS."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr, ValidationError

from server.auth import TokenRegistry, authenticate, bearer_token
from server.config import Settings, is_loopback_host, parse_named_tokens
from server.main import create_app

TOKEN = "test-operator-token-0123456789"  # the conftest's `token` fixture
PUBLIC_PATHS = {"/api/v1/health", "/openapi.json", "/docs"}


# --- token registry -------------------------------------------------------------------------


def test_registry_resolves_names_and_refuses_everything_else() -> None:
    reg = TokenRegistry({"operator": SecretStr("main-secret-1"), "alice": "alice-secret-1"})
    assert reg.names == ("operator", "alice")
    assert reg.resolve("main-secret-1") == "operator"
    assert reg.resolve("alice-secret-1") == "alice"
    for bad in ("main-secret-2", "main-secret-1 ", "", None, "MAIN-SECRET-1", "main-secret"):
        assert reg.resolve(bad) is None
    with pytest.raises(ValueError):
        TokenRegistry({})
    with pytest.raises(ValueError, match="same secret"):
        TokenRegistry({"a": "same-secret-x", "b": "same-secret-x"})


def test_bearer_header_parsing() -> None:
    assert bearer_token("Bearer abc") == "abc"
    assert bearer_token("bearer   abc  ") == "abc"
    for bad in (None, "", "Bearer", "Bearer   ", "Basic abc", "abc", "Token abc"):
        assert bearer_token(bad) is None
    reg = TokenRegistry({"operator": "main-secret-1"})
    assert authenticate(reg, "Bearer main-secret-1") == "operator"
    with pytest.raises(Exception) as info:
        authenticate(reg, "Basic main-secret-1")
    assert info.value.status_code == 401
    assert info.value.headers == {"WWW-Authenticate": "Bearer"}


# --- HTTP -----------------------------------------------------------------------------------


def _protected_operations(app) -> list[tuple[str, str]]:
    ops = []
    for path, item in app.openapi()["paths"].items():
        if path in PUBLIC_PATHS:
            continue
        for method in item:
            ops.append((method.upper(), path.replace("{registration_id}", "0" * 32)))
    return ops


def test_every_non_public_route_needs_a_token(app, client: TestClient, token: str) -> None:
    assert token == TOKEN
    ops = _protected_operations(app)
    assert ("GET", "/api/v1/audit") in ops and ("POST", "/api/v1/registrations") in ops
    for method, path in ops:
        for headers in (
            {},
            {"Authorization": "Bearer wrong-token-value"},
            {"Authorization": f"Basic {TOKEN}"},
            {"Authorization": f"Bearer {TOKEN}x"},
        ):
            r = client.request(method, path, headers=headers, json={})
            assert r.status_code == 401, (method, path, headers, r.text)
            assert r.headers["www-authenticate"] == "Bearer"
            assert r.json()["detail"]["code"] == "unauthorized"


def test_public_routes_need_no_token(client: TestClient) -> None:
    assert client.get("/api/v1/health").status_code == 200
    doc = client.get("/openapi.json")
    assert doc.status_code == 200
    assert doc.json()["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    docs = client.get("/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()


def test_named_tokens_are_accepted(
    client: TestClient, auth, alice, token: str, alice_token: str
) -> None:
    assert client.get("/api/v1/audit", headers=auth).status_code == 200
    assert client.get("/api/v1/audit", headers=alice).status_code == 200
    start = client.get("/api/v1/audit", headers=alice).json()["items"][-1]
    assert start["action"] == "server.start"
    assert start["details"]["token_names"] == ["operator", "alice"]
    assert alice_token not in str(start) and token not in str(start)


# --- settings -------------------------------------------------------------------------------


def test_generated_token_when_none_is_given(tmp_path) -> None:
    s = Settings(data_dir=tmp_path)
    assert s.token_generated and s.token is not None
    assert len(s.token.get_secret_value()) >= 40
    assert Settings(data_dir=tmp_path).token != s.token
    assert not Settings(data_dir=tmp_path, token="explicit-token").token_generated


def test_environment_variables_are_read(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setenv("PPSR_TOKEN", "from-the-environment")
    monkeypatch.setenv("PPSR_TOKENS", "alice:secret-alice, bob:secret-bob")
    monkeypatch.setenv("PPSR_PORT", "8123")
    monkeypatch.setenv("PPSR_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("PPSR_CORS_ORIGINS", "http://localhost:5173,https://example.org")
    s = Settings()
    assert s.port == 8123 and s.data_dir == tmp_path and not s.token_generated
    assert {k: v.get_secret_value() for k, v in s.named_tokens().items()} == {
        "operator": "from-the-environment",
        "alice": "secret-alice",
        "bob": "secret-bob",
    }
    assert s.cors_origins == ["http://localhost:5173", "https://example.org"]
    assert Settings(port=9000).port == 9000  # keyword arguments (CLI flags) win


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("alice", "name:secret"),
        ("alice:short", "shorter"),
        ("operator:long-enough-secret", "reserved"),
        ("al ice:long-enough-secret", "must be"),
        ("a:long-enough-secret,a:other-long-secret", "twice"),
        ("a:long-enough-secret,b:long-enough-secret", "same secret"),
    ],
)
def test_bad_named_tokens_are_refused(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_named_tokens(text)


def test_unsafe_settings_are_refused(tmp_path) -> None:
    with pytest.raises(ValidationError, match="production needs PPSR_TOKEN"):
        Settings(environment="production", data_dir=tmp_path)
    with pytest.raises(ValidationError, match="non-loopback"):
        Settings(host="0.0.0.0", data_dir=tmp_path)
    with pytest.raises(ValidationError, match="at least 8"):
        Settings(token="short")
    with pytest.raises(ValidationError, match="same secret as PPSR_TOKEN"):
        Settings(token="same-secret-1", tokens="alice:same-secret-1")
    with pytest.raises(ValidationError, match="CORS origin"):
        Settings(cors_origins="localhost:3000")
    ok = Settings(host="0.0.0.0", environment="production", token="a-long-explicit-token")
    assert ok.host == "0.0.0.0" and not ok.token_generated
    assert Settings().host == "127.0.0.1" and Settings().cors_origins == []


def test_loopback_detection() -> None:
    for host in ("127.0.0.1", "127.1.2.3", "localhost", "::1", "[::1]"):
        assert is_loopback_host(host)
    for host in ("0.0.0.0", "::", "192.168.1.4", "example.org", ""):
        assert not is_loopback_host(host)


# --- CORS -----------------------------------------------------------------------------------


def test_cors_is_off_by_default(client: TestClient, auth) -> None:
    r = client.get("/api/v1/health", headers={"Origin": "http://evil.example"})
    assert "access-control-allow-origin" not in r.headers
    pre = client.options(
        "/api/v1/audit",
        headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "GET"},
    )
    assert "access-control-allow-origin" not in pre.headers


def test_cors_allows_only_configured_origins(tmp_path) -> None:
    settings = Settings(data_dir=tmp_path, token=TOKEN, cors_origins=["http://localhost:5173"])
    app = create_app(settings)
    with TestClient(app) as c:
        ok = c.get("/api/v1/health", headers={"Origin": "http://localhost:5173"})
        assert ok.headers["access-control-allow-origin"] == "http://localhost:5173"
        other = c.get("/api/v1/health", headers={"Origin": "http://evil.example"})
        assert "access-control-allow-origin" not in other.headers
        pre = c.options(
            "/api/v1/audit",
            headers={
                "Origin": "http://localhost:5173",
                "Access-Control-Request-Method": "GET",
                "Access-Control-Request-Headers": "Authorization",
            },
        )
        assert pre.status_code == 200
        assert "authorization" in pre.headers["access-control-allow-headers"].lower()
