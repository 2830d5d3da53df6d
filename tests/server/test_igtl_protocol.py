"""server.igtl.protocol without a server: header checks, CRC, the messages pyigtl lacks, the
command text."""

from __future__ import annotations

import struct

import numpy as np
import pyigtl
import pytest
from pyigtl.messages import CRC64

from server.igtl.protocol import (
    HEADER_SIZE,
    MAX_BODY_BYTES,
    STATUS_CHECKSUM_ERROR,
    STATUS_ILLEGAL_INSTRUCTION,
    STATUS_OVERFLOW,
    CommandMessage,
    ProtocolError,
    RtsCommandMessage,
    StatusMessage,
    StringMessage,
    command_reply,
    decode,
    parse_command,
    parse_header,
)


def _roundtrip(message: pyigtl.MessageBase) -> pyigtl.MessageBase:
    data = message.pack()
    header = parse_header(data[:HEADER_SIZE])
    assert header.body_size == len(data) - HEADER_SIZE
    out = decode(header, data[HEADER_SIZE:])
    assert out is not None
    return out


def test_transform_point_string_roundtrip() -> None:
    T = np.eye(4)
    T[:3, 3] = [1.5, -2.25, 300.0]
    got = _roundtrip(pyigtl.TransformMessage(T, device_name="NeedleTipToRobot"))
    assert got.device_name == "NeedleTipToRobot"
    np.testing.assert_allclose(got.matrix, T)
    p = _roundtrip(pyigtl.PointMessage(positions=[10.0, 20.0, 30.0], device_name="Target"))
    np.testing.assert_allclose(p.positions[0], [10.0, 20.0, 30.0])
    s = _roundtrip(StringMessage("inserting", device_name="Workphase"))
    assert s.string == "inserting"
    # non-ASCII text goes as UTF-8 (pyigtl's own STRING raises on it)
    assert _roundtrip(StringMessage("Ablation 3 mm ü", device_name="x")).string.endswith("ü")


def test_header_version_2_with_metadata() -> None:
    """An OpenIGTLink v3 client (a Slicer v3 connector) sends header version 2 messages with an
    extended header and metadata: the content is read past them."""
    point = pyigtl.PointMessage(positions=[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], device_name="Target")
    point.header_version = 2
    point.metadata = {"Coordinate": "RAS", "Units": "mm"}
    got = _roundtrip(point)
    np.testing.assert_allclose(got.positions, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert got.metadata == {"Coordinate": "RAS", "Units": "mm"}


def test_command_rts_status_roundtrip() -> None:
    cmd = _roundtrip(CommandMessage(42, "Start", '<Command Name="Start"/>', device_name="ppsr"))
    assert isinstance(cmd, CommandMessage) and cmd.header_version == 2
    assert (cmd.command_id, cmd.command_name, cmd.command) == (
        42,
        "Start",
        '<Command Name="Start"/>',
    )
    rts = _roundtrip(RtsCommandMessage(42, "Start", "<CommandReply/>", device_name="ppsr"))
    assert isinstance(rts, RtsCommandMessage) and rts.message_type == "RTS_COMMAND"
    st = _roundtrip(StatusMessage(2, 7, "fault", "sensor_dropout", device_name="RobotStatus"))
    assert (st.code, st.subcode, st.error_name, st.status_message) == (
        2,
        7,
        "fault",
        "sensor_dropout",
    )


def test_command_layout_is_the_v3_one() -> None:
    """COMMAND body: id uint32, name char[128], encoding uint16, length uint32, text."""
    data = CommandMessage(5, "Abort", "<Command Name='Abort'/>").pack()
    body = data[HEADER_SIZE + 12 :]  # after the 12-byte extended header (header version 2)
    cid, name, enc, length = struct.unpack("> I 128s H I", body[:138])
    assert (cid, name.rstrip(b"\0"), enc, length) == (5, b"Abort", 3, 23)
    assert body[138 : 138 + length] == b"<Command Name='Abort'/>"


def _header(mtype: bytes, size: int, crc: int = 0, version: int = 1) -> bytes:
    return struct.pack("> H 12s 20s I I Q Q", version, mtype, b"dev", 0, 0, size, crc)


@pytest.mark.parametrize(
    ("raw", "kind"),
    [
        (b"\xff" * HEADER_SIZE, "garbage"),
        (_header(b"TRANSFORM", 48, version=77), "garbage"),
        (_header(b"TRANS\x01FORM", 48), "garbage"),
        (_header(b"lower case", 48), "garbage"),
        (_header(b"STRING", MAX_BODY_BYTES + 1), "oversized"),
        (_header(b"STRING", 2**63), "oversized"),
        (b"short", "truncated"),
    ],
)
def test_bad_headers(raw: bytes, kind: str) -> None:
    with pytest.raises(ProtocolError) as err:
        parse_header(raw)
    assert err.value.kind == kind
    if kind == "oversized":
        assert err.value.status_code == STATUS_OVERFLOW


def test_wrong_crc_unknown_type_malformed_body() -> None:
    data = bytearray(pyigtl.TransformMessage(np.eye(4), device_name="Target").pack())
    data[-1] ^= 1
    header = parse_header(bytes(data[:HEADER_SIZE]))
    with pytest.raises(ProtocolError) as err:
        decode(header, bytes(data[HEADER_SIZE:]))
    assert err.value.kind == "crc" and err.value.status_code == STATUS_CHECKSUM_ERROR

    body = b"\0" * 8
    with pytest.raises(ProtocolError) as err:
        decode(parse_header(_header(b"FOOBAR", 8, CRC64(body))), body)
    assert err.value.kind == "unknown_type" and err.value.status_code == STATUS_ILLEGAL_INSTRUCTION
    # a standard type the bridge does not use is not an error
    assert decode(parse_header(_header(b"GET_CAPABIL", 8, CRC64(body))), body) is None
    assert decode(parse_header(_header(b"IMAGE", 8, CRC64(body))), body) is None

    for mtype, bad in [
        (b"TRANSFORM", b"\0" * 10),  # 48 bytes expected
        (b"STRING", struct.pack("> H H", 3, 500) + b"abc"),  # longer than its body
        (b"STRING", struct.pack("> H H", 999, 3) + b"abc"),  # unknown encoding
        (b"STRING", struct.pack("> H H", 3, 2) + b"\xff\xfe"),  # not ASCII
        (b"POINT", b"\0" * 10),  # no whole point
        (b"TRANSFORM", struct.pack("> 12f", *([float("nan")] * 12))),
    ]:
        with pytest.raises(ProtocolError) as err:
            decode(parse_header(_header(mtype, len(bad), CRC64(bad))), bad)
        assert err.value.kind == "malformed", (mtype, bad)


def test_parse_command() -> None:
    assert parse_command('<Command Name="Start" Iterations="3" Speed="2"/>') == (
        "Start",
        {"Iterations": "3", "Speed": "2"},
    )
    # a v3 COMMAND may carry its name only in COMMAND_NAME
    assert parse_command("", "Abort") == ("Abort", {})
    assert parse_command("<Command Seed='2'/>", "Start") == ("Start", {"Seed": "2"})
    assert parse_command('<Command Name="Abort"/>', "Start") == ("Abort", {})
    for bad in [
        "",
        "not xml",
        "<Other Name='x'/>",
        "<Command/>",
        '<!DOCTYPE d [<!ENTITY a "aaaa">]><Command Name="&a;"/>',
        "<Command Name='x' " + "a" * 20000 + "/>",
    ]:
        with pytest.raises(ProtocolError) as err:
            parse_command(bad)
        assert err.value.kind == "bad_command"


def test_command_reply_escapes() -> None:
    text = command_reply("Start", False, 'cannot start in "inserting" <now>', Code="conflict")
    name, attrs = parse_command(text.replace("CommandReply", "Command"))
    assert name == "Start"
    assert attrs == {
        "Status": "FAIL",
        "Message": 'cannot start in "inserting" <now>',
        "Code": "conflict",
    }
