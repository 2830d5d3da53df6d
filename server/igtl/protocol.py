"""OpenIGTLink framing and the messages pyigtl lacks (STATUS, COMMAND, RTS_COMMAND).

pyigtl (0.3) packs and unpacks TRANSFORM, STRING and POINT; it has no STATUS, COMMAND or
RTS_COMMAND, never checks a received CRC and bounds no body size. This module adds those on
top of its :class:`pyigtl.MessageBase` (its header and extended-header code is reused):

* :func:`parse_header` refuses a header that is not OpenIGTLink (version, type and device
  name must be printable ASCII) and a body larger than the bound, *before* the body is read;
* :func:`decode` checks the CRC-64 of the body and unpacks it, refusing malformed bodies and
  type names that are not OpenIGTLink types; a standard type the bridge does not use (IMAGE,
  GET_CAPABIL, ...) decodes to None;
* :class:`CommandMessage` / :class:`RtsCommandMessage` follow the OpenIGTLink v3 COMMAND
  layout (``COMMAND_ID`` uint32, ``COMMAND_NAME`` char[128], ``ENCODING`` uint16,
  ``LENGTH`` uint32, the command text) with header version 2; :class:`StatusMessage` the STATUS
  layout (code uint16, sub code int64, error name char[20], a null-terminated message).

Every refusal is a :class:`ProtocolError` carrying the STATUS code the peer is told.
"""

from __future__ import annotations

import re
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import Any

import pyigtl  # type: ignore[import-untyped]
from pyigtl.messages import CRC64, MessageBase  # type: ignore[import-untyped]

HEADER_SIZE = MessageBase.IGTL_HEADER_SIZE  # 58
#: Largest body accepted from a client [bytes] (a TRANSFORM is 48, a POINT 136 per point).
MAX_BODY_BYTES = 64 * 1024
#: Length of COMMAND_NAME in a COMMAND / RTS_COMMAND body.
COMMAND_NAME_SIZE = 128
#: Longest text in a command (its XML) [characters].
MAX_COMMAND_CHARS = 16 * 1024

# STATUS codes of the OpenIGTLink specification (the ones used here).
STATUS_OK = 1
STATUS_UNKNOWN_ERROR = 2
STATUS_OVERFLOW = 8
STATUS_CHECKSUM_ERROR = 9
STATUS_ILLEGAL_INSTRUCTION = 12

#: The message types of the OpenIGTLink specification (v1-v3), with their GET_/STT_/STP_/RTS_
#: variants: a client may send any of these; the bridge uses TRANSFORM, POINT, STRING and
#: COMMAND and ignores the rest. Anything else is not OpenIGTLink.
_BASE_TYPES = (
    "TRANSFORM",
    "QTRANS",
    "POSITION",
    "IMAGE",
    "STATUS",
    "CAPABILITY",
    "IMGMETA",
    "LBMETA",
    "COLORT",
    "POINT",
    "TRAJ",
    "TDATA",
    "QTDATA",
    "SENSOR",
    "STRING",
    "NDARRAY",
    "BIND",
    "POLYDATA",
    "COMMAND",
    "VIDEO",
    "VIDEOMETA",
    "UNIT",
    "QUERY",
)
STANDARD_TYPES: frozenset[str] = frozenset(
    [*_BASE_TYPES, "GET_CAPABIL", "GET_IMGMETA", "GET_LBMETA", "GET_COLORT", "GET_TRAJ"]
    + [f"{p}_{t}" for p in ("GET", "STT", "STP", "RTS") for t in _BASE_TYPES]
    + ["RTS_CAPABIL", "STT_QTDATA", "STP_QTDATA", "RTS_QTDATA", "RTS_TDATA"]
)

_PRINTABLE = re.compile(r"^[\x20-\x7e]*$")
_TYPE_NAME = re.compile(r"^[A-Z0-9_]{1,12}$")


class ProtocolError(Exception):
    """A client sent something that is not valid OpenIGTLink; the connection is dropped.

    Attributes:
        status_code: The STATUS code the client is told (``STATUS_*``).
        kind: A short name of what was wrong (``garbage``, ``oversized``, ``crc``,
            ``unknown_type``, ``malformed``, ``truncated``).
    """

    def __init__(self, message: str, *, kind: str, status_code: int = STATUS_UNKNOWN_ERROR):
        super().__init__(message)
        self.kind = kind
        self.status_code = status_code


@dataclass(frozen=True)
class Header:
    """The fixed 58-byte OpenIGTLink header."""

    version: int
    message_type: str
    device_name: str
    timestamp: float
    body_size: int
    crc: int

    def fields(self) -> dict[str, Any]:
        """The dict :meth:`pyigtl.MessageBase.unpack` takes."""
        return {
            "header_version": self.version,
            "message_type": self.message_type,
            "device_name": self.device_name,
            "timestamp": self.timestamp,
            "body_size": self.body_size,
        }


_HEADER = struct.Struct("> H 12s 20s I I Q Q")


def _text(raw: bytes, what: str) -> str:
    text = raw.rstrip(b"\0")
    try:
        out = text.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(f"the {what} is not ASCII", kind="garbage") from None
    if "\0" in out or not _PRINTABLE.match(out):
        raise ProtocolError(f"the {what} has unprintable characters", kind="garbage")
    return out


def parse_header(data: bytes, *, max_body_bytes: int = MAX_BODY_BYTES) -> Header:
    """The header of a message, checked before its body is read.

    Raises:
        ProtocolError: Not an OpenIGTLink header (``garbage``), or a body larger than
            ``max_body_bytes`` (``oversized``).
    """
    if len(data) != HEADER_SIZE:
        raise ProtocolError(f"a header is {HEADER_SIZE} bytes, got {len(data)}", kind="truncated")
    version, mtype, device, sec, frac, size, crc = _HEADER.unpack(data)
    if version not in (1, 2, 3):
        raise ProtocolError(f"header version {version} is not OpenIGTLink", kind="garbage")
    message_type = _text(mtype, "message type")
    if not _TYPE_NAME.match(message_type):
        raise ProtocolError(f"{message_type!r} is not a message type name", kind="garbage")
    device_name = _text(device, "device name")
    if size > max_body_bytes:
        raise ProtocolError(
            f"a {message_type} body of {size} bytes is over the limit of {max_body_bytes}",
            kind="oversized",
            status_code=STATUS_OVERFLOW,
        )
    timestamp = sec + pyigtl.messages._igtl_frac_to_nanosec(frac) * 1e-9
    return Header(version, message_type, device_name, timestamp, size, crc)


def decode(header: Header, body: bytes) -> MessageBase | None:
    """The message of a checked header and its body; None for a standard type not used here.

    Raises:
        ProtocolError: Wrong CRC (``crc``), not an OpenIGTLink type (``unknown_type``), or a
            body that does not unpack (``malformed``).
    """
    if len(body) != header.body_size:
        raise ProtocolError("the body is shorter than its header says", kind="truncated")
    if CRC64(body) != header.crc:
        raise ProtocolError(
            f"wrong CRC on a {header.message_type} message",
            kind="crc",
            status_code=STATUS_CHECKSUM_ERROR,
        )
    cls = MESSAGE_TYPES.get(header.message_type)
    if cls is None:
        if header.message_type in STANDARD_TYPES:
            return None
        raise ProtocolError(
            f"{header.message_type!r} is not an OpenIGTLink message type",
            kind="unknown_type",
            status_code=STATUS_ILLEGAL_INSTRUCTION,
        )
    message = cls()
    try:
        message.unpack(header.fields(), body)
        _check_unpacked(message, body)
    except ProtocolError:
        raise
    except Exception as exc:  # struct.error, UnicodeDecodeError, pyigtl's own raise("...")
        raise ProtocolError(
            f"a malformed {header.message_type} body: {type(exc).__name__}", kind="malformed"
        ) from None
    return message


def _check_unpacked(message: MessageBase, body: bytes) -> None:
    """What pyigtl's unpack does not check: a POINT body of whole points, finite numbers."""
    if isinstance(message, pyigtl.PointMessage):
        if not message.positions:
            raise ProtocolError("a POINT message without points", kind="malformed")
    if isinstance(message, pyigtl.TransformMessage):
        import numpy as np

        if not np.all(np.isfinite(message.matrix)):
            raise ProtocolError("a TRANSFORM with non-finite numbers", kind="malformed")


def _encode(text: str) -> tuple[bytes, int]:
    """ASCII (MIBenum 3) when possible, else UTF-8 (106)."""
    try:
        return text.encode("ascii"), MessageBase.IANA_CHARACTER_SET_ASCII
    except UnicodeEncodeError:
        return text.encode("utf-8"), MessageBase.IANA_CHARACTER_SET_UTF8


def _decode(raw: bytes, encoding: int) -> str:
    if encoding == MessageBase.IANA_CHARACTER_SET_ASCII:
        return raw.decode("ascii")
    if encoding == MessageBase.IANA_CHARACTER_SET_UTF8:
        return raw.decode("utf-8")
    raise ProtocolError(f"unsupported text encoding (MIBenum {encoding})", kind="malformed")


class StringMessage(pyigtl.StringMessage):
    """pyigtl's STRING, packing non-ASCII text as UTF-8 (pyigtl's own raises on it) and
    refusing an unknown encoding with a :class:`ProtocolError`."""

    def _pack_content(self) -> bytes:
        raw, encoding = _encode(self.string)
        return struct.pack("> H H", encoding, len(raw)) + raw

    def _unpack_content(self, content: bytes) -> None:
        encoding, length = struct.unpack("> H H", content[:4])
        if length > len(content) - 4:
            raise ProtocolError("a STRING longer than its body", kind="malformed")
        self.string = _decode(content[4 : 4 + length], encoding)


class StatusMessage(MessageBase):
    """OpenIGTLink STATUS: code, sub code, error name (<= 20 bytes) and a message."""

    def __init__(
        self,
        code: int = STATUS_OK,
        subcode: int = 0,
        error_name: str = "",
        status_message: str = "",
        timestamp: float | None = None,
        device_name: str | None = None,
    ) -> None:
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "STATUS"
        self.code = int(code)
        self.subcode = int(subcode)
        self.error_name = str(error_name)
        self.status_message = str(status_message)
        self._valid_message = True

    def _pack_content(self) -> bytes:
        name = self.error_name.encode("ascii", "replace")[:20]
        text = self.status_message.encode("utf-8")
        return struct.pack("> H q 20s", self.code, self.subcode, name) + text + b"\0"

    def _unpack_content(self, content: bytes) -> None:
        self.code, self.subcode, name = struct.unpack("> H q 20s", content[:30])
        self.error_name = name.rstrip(b"\0").decode("ascii", "replace")
        self.status_message = content[30:].split(b"\0", 1)[0].decode("utf-8", "replace")


class CommandMessage(MessageBase):
    """OpenIGTLink v3 COMMAND (header version 2): id, name and the command text (XML)."""

    TYPE = "COMMAND"

    def __init__(
        self,
        command_id: int = 0,
        command_name: str = "",
        command: str = "",
        timestamp: float | None = None,
        device_name: str | None = None,
    ) -> None:
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = self.TYPE
        self.header_version = 2
        self.command_id = int(command_id)
        self.command_name = str(command_name)
        self.command = str(command)
        self._valid_message = True

    def _pack_content(self) -> bytes:
        name = self.command_name.encode("ascii", "replace")[:COMMAND_NAME_SIZE]
        raw, encoding = _encode(self.command)
        head = struct.pack(
            f"> I {COMMAND_NAME_SIZE}s H I", self.command_id, name, encoding, len(raw)
        )
        return head + raw

    def _unpack_content(self, content: bytes) -> None:
        size = 4 + COMMAND_NAME_SIZE + 2 + 4
        cid, name, encoding, length = struct.unpack(f"> I {COMMAND_NAME_SIZE}s H I", content[:size])
        if length > len(content) - size:
            raise ProtocolError(f"a {self.TYPE} longer than its body", kind="malformed")
        self.command_id = cid
        self.command_name = _text(name, "command name")
        self.command = _decode(content[size : size + length], encoding)


class RtsCommandMessage(CommandMessage):
    """OpenIGTLink v3 RTS_COMMAND: the answer to a COMMAND (same layout, same id)."""

    TYPE = "RTS_COMMAND"


#: The message classes the bridge decodes, by type name.
MESSAGE_TYPES: dict[str, type[MessageBase]] = {
    "TRANSFORM": pyigtl.TransformMessage,
    "POINT": pyigtl.PointMessage,
    "STRING": StringMessage,
    "STATUS": StatusMessage,
    "COMMAND": CommandMessage,
    "RTS_COMMAND": RtsCommandMessage,
}


# --- command text (XML) ---------------------------------------------------------------------


def parse_command(text: str, default_name: str = "") -> tuple[str, dict[str, str]]:
    """``<Command Name="Start" Iterations="3" .../>`` -> ``("Start", {"Iterations": "3"})``.

    Args:
        text: The command text.
        default_name: The name when the element has no ``Name`` attribute, or when the text
            is blank (a v3 COMMAND carries its name in COMMAND_NAME too).

    Raises:
        ProtocolError: Not one XML element named Command with a Name attribute (kind
            ``bad_command``; the client gets a FAIL answer, the connection stays).
    """
    if len(text) > MAX_COMMAND_CHARS:
        raise ProtocolError(
            f"a command longer than {MAX_COMMAND_CHARS} characters", kind="bad_command"
        )
    if not text.strip() and default_name:
        return default_name, {}
    if "<!" in text:
        raise ProtocolError("DOCTYPE and ENTITY are not accepted in a command", kind="bad_command")
    try:
        root = ET.fromstring(text.strip())
    except ET.ParseError as exc:
        raise ProtocolError(f"the command is not XML: {exc}", kind="bad_command") from None
    if root.tag != "Command":
        raise ProtocolError(
            f"the command element must be <Command>, got <{root.tag}>", kind="bad_command"
        )
    attrs = dict(root.attrib)
    name = attrs.pop("Name", "") or default_name
    if not name:
        raise ProtocolError("the command has no Name attribute", kind="bad_command")
    return name, attrs


def command_reply(name: str, success: bool, message: str, **extra: Any) -> str:
    """The answer text: ``<CommandReply Name=".." Status="SUCCESS|FAIL" Message=".." .../>``."""
    attrs = {"Name": name, "Status": "SUCCESS" if success else "FAIL", "Message": message}
    attrs.update({k: str(v) for k, v in extra.items() if v is not None})
    return ET.tostring(ET.Element("CommandReply", attrs), encoding="unicode")
