"""The rig protocol codec: byte layouts, round trips, rejection, and a fuzz of the decoders."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pam_control import rigproto as rp
from pam_control.rigproto import (
    COMMAND_SIZE,
    MEASUREMENT_SIZE,
    Command,
    Measurement,
    PacketError,
    decode,
    decode_command,
    decode_measurement,
    encode_command,
    encode_measurement,
    seq_delta,
    seq_next,
)

U32 = st.integers(0, 2**32 - 1)
VOLTS = st.floats(0.0, 5.0, allow_nan=False)
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
FUZZ = settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# -- layouts, byte by byte (the tables of docs/rig-protocol.md) -------------------------------


def test_command_layout_by_hand() -> None:
    pkt = encode_command(0x01020304, 2.5, 1.5, rp.CMD_HOLD)
    expected = (
        b"PAMC"  # 0-3 magic
        + b"\x01"  # 4 version
        + b"\x01"  # 5 flags: HOLD
        + b"\x00\x00"  # 6-7 reserved
        + b"\x01\x02\x03\x04"  # 8-11 seq, big-endian
        + b"\x00\x00\x00\x00"  # 12-15 reserved
        + bytes.fromhex("4004000000000000")  # 16-23 u1 = 2.5 as IEEE 754 binary64, big-endian
        + bytes.fromhex("3ff8000000000000")  # 24-31 u2 = 1.5
    )
    assert pkt == expected
    assert len(pkt) == COMMAND_SIZE == 32


def test_measurement_layout_by_hand() -> None:
    pkt = encode_measurement(7, 0xFFFFFFFE, 1234, 0x0102030405060708, -20.0, 0x81)
    expected = (
        b"PAMM"
        + b"\x01"  # version
        + b"\x81"  # status: HOLDING | EMULATED
        + b"\x00\x00"
        + b"\x00\x00\x00\x07"  # 8-11 seq
        + b"\xff\xff\xff\xfe"  # 12-15 echo_seq
        + b"\x00\x00\x04\xd2"  # 16-19 echo_age_us = 1234
        + b"\x00\x00\x00\x00"  # 20-23 reserved
        + b"\x01\x02\x03\x04\x05\x06\x07\x08"  # 24-31 t_us
        + bytes.fromhex("c034000000000000")  # 32-39 theta = -20.0
    )
    assert pkt == expected
    assert len(pkt) == MEASUREMENT_SIZE == 40


def test_decode_hand_built_packets() -> None:
    # Built with an independent struct format (network order "!" rather than ">").
    cmd = struct.pack("!4sBBHIIdd", b"PAMC", 1, 0, 0, 42, 0, 3.25, 0.75)
    assert decode_command(cmd) == Command(42, 3.25, 0.75, 0)
    meas = struct.pack("!4sBBHIIIIQd", b"PAMM", 1, 2, 0, 9, 8, 77, 0, 123456, 12.5)
    m = decode_measurement(meas)
    assert m == Measurement(9, 8, 77, 123456, 12.5, 2)
    assert m.fault  # CMD_TIMEOUT is a fault bit
    assert rp.status_names(m.status) == ["cmd_timeout"]


def test_reserved_fields_are_ignored_on_receipt() -> None:
    # Reserved bytes may carry something in a compatible future revision of version 1.
    raw = bytearray(encode_command(5, 2.0, 2.0))
    raw[6:8] = b"\xaa\xbb"
    raw[12:16] = b"\x11\x22\x33\x44"
    assert decode_command(bytes(raw)) == Command(5, 2.0, 2.0, 0)


# -- round trips -------------------------------------------------------------------------------


@given(U32, VOLTS, VOLTS, st.integers(0, 255))
def test_command_round_trip(seq: int, u1: float, u2: float, flags: int) -> None:
    c = decode_command(encode_command(seq, u1, u2, flags))
    assert c == Command(seq, u1, u2, flags)
    assert c.hold == bool(flags & 1)
    assert decode(encode_command(seq, u1, u2, flags)) == c


@given(U32, U32, U32, st.integers(0, 2**64 - 1), ANY_FLOAT, st.integers(0, 255))
def test_measurement_round_trip(
    seq: int, echo: int, age: int, t_us: int, theta: float, status: int
) -> None:
    m = decode_measurement(encode_measurement(seq, echo, age, t_us, theta, status))
    assert (m.seq, m.echo_seq, m.echo_age_us, m.t_us, m.status) == (seq, echo, age, t_us, status)
    # Bit-exact, NaN included: the codec does not judge theta, the server does.
    assert struct.pack(">d", m.theta_deg) == struct.pack(">d", theta)


# -- rejection ---------------------------------------------------------------------------------


@pytest.mark.parametrize("n", range(COMMAND_SIZE))
def test_every_truncated_command_is_rejected(n: int) -> None:
    with pytest.raises(PacketError) as ei:
        decode_command(encode_command(1, 2.0, 2.0)[:n])
    assert ei.value.reason in ("truncated", "magic")


@pytest.mark.parametrize("n", range(MEASUREMENT_SIZE))
def test_every_truncated_measurement_is_rejected(n: int) -> None:
    with pytest.raises(PacketError, match=r"truncated|magic"):
        decode_measurement(encode_measurement(1, 1, 0, 0, 1.0)[:n])


@pytest.mark.parametrize(
    ("mutate", "reason", "match"),
    [
        (lambda b: b"XAMC" + b[4:], "magic", "not a command packet"),
        (lambda b: b[:4] + b"\x02" + b[5:], "version", "version 2 unsupported"),
        (lambda b: b + b"\x00", "length", "too long: 33 bytes"),
        (lambda b: b[:16] + struct.pack(">d", 5.5) + b[24:], "range", r"\[0, 5\] V"),
        (lambda b: b[:16] + struct.pack(">d", -0.1) + b[24:], "range", r"\[0, 5\] V"),
        (lambda b: b[:24] + struct.pack(">d", math.nan) + b[32:], "range", "nan"),
        (lambda b: b[:24] + struct.pack(">d", math.inf) + b[32:], "range", "inf"),
    ],
)
def test_bad_commands_are_rejected_with_a_reason(mutate, reason: str, match: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(PacketError, match=match) as ei:
        decode_command(mutate(encode_command(3, 2.0, 2.0)))
    assert ei.value.reason == reason


def test_a_command_is_not_a_measurement_and_vice_versa() -> None:
    with pytest.raises(PacketError, match="not a measurement"):
        decode_measurement(encode_command(1, 2.0, 2.0))
    with pytest.raises(PacketError, match="not a command"):
        decode_command(encode_measurement(1, 1, 0, 0, 0.0))


@pytest.mark.parametrize("obj", [None, "PAMC", 42, 1.5, [1, 2], object()])
def test_non_bytes_are_rejected(obj: object) -> None:
    for fn in (decode_command, decode_measurement, decode):
        with pytest.raises(PacketError, match="must be bytes") as ei:
            fn(obj)
        assert ei.value.reason == "type"


def test_bytearray_and_memoryview_are_accepted() -> None:
    pkt = encode_measurement(1, 2, 3, 4, 5.0)
    assert decode_measurement(bytearray(pkt)) == decode_measurement(memoryview(pkt))


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"u1_v": 5.01}, "u1_v"),
        ({"u2_v": math.nan}, "u2_v"),
        ({"seq": -1}, "out of range"),
        ({"seq": 2**32}, "out of range"),
        ({"flags": 256}, "out of range"),
    ],
)
def test_encoder_rejects_out_of_range_fields(kw: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"seq": 1, "u1_v": 2.0, "u2_v": 2.0, "flags": 0} | kw
    with pytest.raises(PacketError, match=match):
        encode_command(**args)  # type: ignore[arg-type]


def test_measurement_encoder_rejects_out_of_range_fields() -> None:
    with pytest.raises(PacketError, match="out of range"):
        encode_measurement(1, 1, 2**32, 0, 0.0)
    with pytest.raises(PacketError, match="out of range"):
        encode_measurement(1, 1, 0, -1, 0.0)


# -- sequence arithmetic -----------------------------------------------------------------------


@given(U32, st.integers(-(2**31), 2**31 - 1))
def test_seq_delta_is_the_signed_distance_mod_2_32(a: int, n: int) -> None:
    b = (a + n) % 2**32
    assert seq_delta(b, a) == n
    if n != -(2**31):
        assert seq_delta(a, b) == -n


def test_seq_next_wraps_and_skips_zero() -> None:
    assert seq_next(0) == 1
    assert seq_next(41) == 42
    assert seq_next(2**32 - 1) == 1
    assert seq_delta(1, 2**32 - 1) == 2  # across the wrap, still "newer"


# -- the fuzz: nothing but PacketError escapes the decoders ------------------------------------


def _decoders_return_or_raise_packet_error(data: object) -> None:
    for fn, kind in ((decode_command, Command), (decode_measurement, Measurement)):
        try:
            out = fn(data)
        except PacketError as exc:
            assert exc.reason in ("type", "truncated", "magic", "version", "length", "range")
            assert str(exc)
        else:
            assert isinstance(out, kind)
    try:
        out2 = decode(data)
    except PacketError:
        pass
    else:
        assert isinstance(out2, Command | Measurement)


@pytest.mark.slow
@FUZZ
@given(st.binary(max_size=128))
def test_fuzz_garbage(data: bytes) -> None:
    _decoders_return_or_raise_packet_error(data)


_VALID = st.one_of(
    st.builds(encode_command, U32, VOLTS, VOLTS, st.integers(0, 255)),
    st.builds(
        encode_measurement, U32, U32, U32, st.integers(0, 2**64 - 1), ANY_FLOAT, st.integers(0, 255)
    ),
)


@pytest.mark.slow
@FUZZ
@given(_VALID, st.data())
def test_fuzz_mutated_valid_packets(pkt: bytes, data: st.DataObject) -> None:
    """Truncate, extend, or overwrite bytes of valid packets: the hard cases for a decoder."""
    raw = bytearray(pkt)
    op = data.draw(st.sampled_from(["truncate", "extend", "flip", "splice"]))
    if op == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    elif op == "extend":
        raw += data.draw(st.binary(min_size=1, max_size=32))
    elif op == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
    else:
        i = data.draw(st.integers(0, len(raw)))
        raw[i:] = data.draw(st.binary(max_size=48))
    _decoders_return_or_raise_packet_error(bytes(raw))
    _decoders_return_or_raise_packet_error(memoryview(raw))


@pytest.mark.slow
@FUZZ
@given(
    st.one_of(
        st.none(),
        st.integers(),
        st.floats(),
        st.text(max_size=50),
        st.lists(st.integers(0, 255), max_size=50),
        st.binary(max_size=50).map(bytearray),
    )
)
def test_fuzz_wrong_types(obj: object) -> None:
    _decoders_return_or_raise_packet_error(obj)


def test_exotic_memoryviews_raise_packet_error_only() -> None:
    import array

    mv = memoryview(array.array("d", [1.0, 2.0, 3.0, 4.0, 5.0]))
    _decoders_return_or_raise_packet_error(mv)
    _decoders_return_or_raise_packet_error(memoryview(b"PAMM" * 20)[::2])
