"""Viser 1.1.1 wire format helpers (for tests, the benchmark and debugging tools).

Server -> client frame (``infra/_infra.py: _message_producer``)::

    [8 bytes] decompressed msgpack size (little-endian uint64)
    [8 bytes] compressed msgpack size (little-endian uint64)
    [N bytes] zstd-compressed msgpack {"messages": [...], "timestampSec", "binaryBufferLengths"}
    [...]     8-byte aligned raw binary buffers (numpy arrays, left as placeholders here)

Client -> server frame: one msgpack map, its ``"type"`` the message class name.
"""

from __future__ import annotations

from typing import Any

import msgspec
import numpy as np
import zstandard

from ppsr_core.errors import InvalidInputError

__all__ = ["decode_server_frame", "encode_client_message"]

_HEADER_BYTES = 16


def decode_server_frame(frame: bytes, *, arrays: bool = False) -> list[dict[str, Any]]:
    """The messages (dicts with a ``"type"`` key) carried by one server -> client frame.

    With ``arrays=True`` the binary placeholders (``{"__binary_index": i, "dtype": ...}``) are
    replaced by the numpy arrays (1-D, read-only) they stand for; else they stay placeholders.

    Raises:
        InvalidInputError: Not a Viser frame.
    """
    if not isinstance(frame, bytes | bytearray) or len(frame) < _HEADER_BYTES:
        raise InvalidInputError("not a viser server frame (too short or not bytes)")
    inner_size = int.from_bytes(frame[0:8], "little")
    compressed_size = int.from_bytes(frame[8:16], "little")
    if _HEADER_BYTES + compressed_size > len(frame):
        raise InvalidInputError("not a viser server frame (sizes exceed the frame)")
    try:
        inner = zstandard.ZstdDecompressor().decompress(
            bytes(frame[_HEADER_BYTES : _HEADER_BYTES + compressed_size]),
            max_output_size=inner_size,
        )
        payload = msgspec.msgpack.decode(inner)
    except (zstandard.ZstdError, msgspec.DecodeError) as exc:
        raise InvalidInputError(f"not a viser server frame: {exc}") from None
    messages = payload.get("messages") if isinstance(payload, dict) else None
    if not isinstance(messages, list):
        raise InvalidInputError("viser server frame without a message list")
    if arrays:
        buffers = _buffers(frame, _HEADER_BYTES + compressed_size, payload)
        messages = [_resolve(m, buffers) for m in messages]
    return messages


def _buffers(frame: bytes, offset: int, payload: dict[str, Any]) -> list[memoryview]:
    """The raw buffers after the compressed msgpack, each 8-byte aligned."""
    out = []
    view = memoryview(frame)
    for length in payload.get("binaryBufferLengths") or ():
        offset += (8 - offset % 8) % 8
        if offset + int(length) > len(frame):
            raise InvalidInputError("not a viser server frame (a buffer exceeds the frame)")
        out.append(view[offset : offset + int(length)])
        offset += int(length)
    return out


def _resolve(obj: Any, buffers: list[memoryview]) -> Any:
    if isinstance(obj, dict):
        if "__binary_index" in obj and "dtype" in obj:
            index = int(obj["__binary_index"])
            if not 0 <= index < len(buffers):
                raise InvalidInputError("viser frame placeholder without its buffer")
            return np.frombuffer(buffers[index], dtype=np.dtype(str(obj["dtype"])))
        return {k: _resolve(v, buffers) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_resolve(v, buffers) for v in obj]
    return obj


def encode_client_message(message_type: str, **fields: Any) -> bytes:
    """A client -> server frame for ``message_type`` with the given fields."""
    return msgspec.msgpack.encode({"type": message_type, **fields})
