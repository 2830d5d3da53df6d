"""Request bodies the API must refuse cleanly: over the size limit (with a Content-Length and
chunked), deeply nested, not JSON, empty, undecodable.

Parametrized over every OpenAPI operation that takes a JSON body (``body_operation``), so a new
route gets the same treatment. The app runs with a 4 KiB body limit to keep the bodies small.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from reliability_support import AUTH, TOKEN, Operation, headless_settings

from server.main import create_app
from server.store import Store

LIMIT_BYTES = 4096
#: Wall-clock bound for one refused request [s] (parsing must not be quadratic or hang).
REFUSAL_TIME_S = 2.0


@pytest.fixture(scope="module")
def limited_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    data_dir = tmp_path_factory.mktemp("limits") / "data"
    store = Store.open(data_dir)
    # One limit for every route here (the two trace routes' larger default limit is tested in
    # tests/server/test_trace_inputs.py).
    settings = headless_settings(
        data_dir=data_dir,
        token=TOKEN,
        max_body_bytes=LIMIT_BYTES,
        max_trace_body_bytes=LIMIT_BYTES,
    )
    app = create_app(settings, store=store)
    try:
        with TestClient(app, raise_server_exceptions=False) as client:
            yield client
    finally:
        store.close()


@pytest.fixture
def client(limited_client: TestClient) -> Iterator[TestClient]:
    before = limited_client.app.state.internal_errors
    yield limited_client
    assert limited_client.app.state.internal_errors == before, "a request reached the 500 handler"


def _url(op: Operation) -> str:
    path = op.path
    for name in op.path_params:
        path = path.replace("{" + name + "}", "0" * 32)
    return path


def _post(client: TestClient, op: Operation, content, content_type="application/json", **kw):
    headers = {**AUTH, **({"Content-Type": content_type} if content_type else {})}
    t0 = time.perf_counter()
    r = client.request(op.method, _url(op), content=content, headers=headers, **kw)
    elapsed = time.perf_counter() - t0
    assert elapsed < REFUSAL_TIME_S, f"{op.label} took {elapsed:.2f} s to answer"
    assert r.status_code < 500, (op.label, r.status_code, r.text[:300])
    return r


def _padded_json(size: int) -> bytes:
    """A JSON object of exactly ``size`` bytes (one unknown string field)."""
    head, tail = b'{"padding": "', b'"}'
    return head + b"a" * (size - len(head) - len(tail)) + tail


def _assert_413(r) -> None:
    assert r.status_code == 413, r.text[:300]
    detail = r.json()["detail"]
    assert detail["code"] == "body_too_large"
    assert str(LIMIT_BYTES) in detail["message"]


def test_body_over_limit_with_content_length_gets_413(client, body_operation) -> None:
    body = _padded_json(LIMIT_BYTES + 1)
    r = _post(client, body_operation, body)
    _assert_413(r)
    assert r.json()["detail"]["details"]["content_length"] == LIMIT_BYTES + 1


def test_chunked_body_over_limit_gets_413(client, body_operation) -> None:
    body = _padded_json(4 * LIMIT_BYTES)
    chunks = [body[i : i + 1000] for i in range(0, len(body), 1000)]
    sent_headers: dict[str, str] = {}

    def stream() -> Iterator[bytes]:
        yield from chunks

    def record(request) -> None:
        sent_headers.update(request.headers)

    client.event_hooks["request"] = [record]
    try:
        r = _post(client, body_operation, stream())
    finally:
        client.event_hooks["request"] = []
    assert "content-length" not in sent_headers
    assert sent_headers.get("transfer-encoding") == "chunked"
    _assert_413(r)


def test_body_at_the_limit_is_read_and_validated(client, body_operation) -> None:
    """Control for the two tests above: a body of exactly the limit is not refused for size,
    and the unknown padding field is refused by validation (422 naming it)."""
    r = _post(client, body_operation, _padded_json(LIMIT_BYTES))
    assert r.status_code == 422, r.text[:300]
    locs = [item["loc"] for item in r.json()["detail"]]
    assert any("padding" in loc for loc in locs), r.text[:300]


@pytest.mark.parametrize("shape", ["list", "object", "in_a_field"])
def test_deeply_nested_json_is_refused(client, body_operation, shape: str) -> None:
    depth = LIMIT_BYTES // 2 - 20  # as deep as the size limit allows
    if shape == "list":
        body = b"[" * depth + b"]" * depth
    elif shape == "object":
        depth = LIMIT_BYTES // 8
        body = b'{"a":' * depth + b"1" + b"}" * depth
    else:
        depth = LIMIT_BYTES // 2 - 40
        body = b'{"name": ' + b"[" * depth + b"]" * depth + b"}"
    assert len(body) <= LIMIT_BYTES
    r = _post(client, body_operation, body)
    assert r.status_code in (400, 422), r.text[:300]
    assert "detail" in r.json()


def test_deep_nesting_under_the_default_limit_is_refused(tmp_path, body_operation) -> None:
    """With the default 1 MiB limit: half a million nested lists."""
    store = Store.open(tmp_path / "data")
    app = create_app(headless_settings(data_dir=tmp_path / "data", token=TOKEN), store=store)
    depth = app.state.settings.max_body_bytes // 2 - 1
    try:
        with TestClient(app, raise_server_exceptions=False) as c:
            r = _post(c, body_operation, b"[" * depth + b"]" * depth)
        assert r.status_code in (400, 422), r.text[:300]
        assert app.state.internal_errors == 0
    finally:
        store.close()


@pytest.mark.parametrize(
    "content_type",
    [
        "text/plain",
        "application/x-www-form-urlencoded",
        "multipart/form-data; boundary=xyz",
        "application/xml",
        "application/octet-stream",
        None,
    ],
)
def test_non_json_content_type_is_refused(client, body_operation, content_type) -> None:
    body = json.dumps({"scenario": "paper", "fiducials_ct": [[0, 0, 0]] * 4}).encode()
    r = _post(client, body_operation, body, content_type=content_type)
    assert r.status_code in (415, 422), (content_type, r.status_code, r.text[:300])
    if r.status_code == 422:
        locs = [item["loc"] for item in r.json()["detail"]]
        assert ["body"] in locs, r.text[:300]


@pytest.mark.parametrize("content_type", ["application/json", None])
def test_empty_body_is_refused_when_a_body_is_required(client, body_operation, content_type):
    required = body_operation.spec["requestBody"].get("required", False)
    r = _post(client, body_operation, b"", content_type=content_type)
    if not required:
        # An optional body may be left out; the answer must then be a documented one.
        assert str(r.status_code) in body_operation.spec["responses"], r.text[:300]
        return
    assert r.status_code == 422, r.text[:300]
    assert r.json()["detail"][0]["loc"] == ["body"]
    assert r.json()["detail"][0]["type"] == "missing"


@pytest.mark.parametrize("body", [b"null", b"42", b'"text"', b"[]", b"true", b"[{}]"])
def test_non_object_json_is_refused(client, body_operation, body: bytes) -> None:
    r = _post(client, body_operation, body)
    assert r.status_code == 422, (body, r.text[:300])
    assert r.json()["detail"][0]["loc"][0] == "body"


@pytest.mark.parametrize(
    "body",
    [
        b'{"name": "\xff\xfe"}',  # not UTF-8
        b'{"name": ',  # truncated
        b"{'name': 1}",  # Python, not JSON
        b'{"name": 1,}',  # trailing comma
        b"\x00\x01\x02",
    ],
)
def test_undecodable_body_gets_400_or_422(client, body_operation, body: bytes) -> None:
    r = _post(client, body_operation, body)
    assert r.status_code in (400, 422), (body, r.text[:300])
    assert str(r.status_code) in body_operation.spec["responses"]
