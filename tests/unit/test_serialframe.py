"""The serial transport's framing: COBS, CRC-16/CCITT-FALSE, the deframer, and the golden file.

The golden packets (``firmware/golden/packets.txt``) are read here and by the firmware's host
tests, so the Python codec and the C core are checked against the same bytes.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pam_control.rigproto import (
    decode_command,
    decode_measurement,
    encode_command,
    encode_measurement,
)
from pam_control.serialframe import (
    MAX_FRAME,
    MAX_PAYLOAD,
    Deframer,
    FrameError,
    cobs_decode,
    cobs_encode,
    crc16_ccitt_false,
    decode_frame,
    encode_frame,
)

GOLDEN = Path(__file__).resolve().parents[2] / "firmware" / "golden" / "packets.txt"


def golden_records() -> list[list[str]]:
    """The golden file's records, each split on spaces (comments and blank lines skipped)."""
    out = []
    for line in GOLDEN.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            out.append(line.split(" "))
    return out


# -- COBS and CRC by hand -----------------------------------------------------------------------

COBS_VECTORS = [
    ("", "01"),
    ("00", "0101"),
    ("0000", "010101"),
    ("001100", "01021101"),
    ("11220033", "0311220233"),
    ("11223344", "0511223344"),
    ("11000000", "0211010101"),
]


@pytest.mark.parametrize(("raw", "enc"), COBS_VECTORS)
def test_cobs_vectors(raw: str, enc: str) -> None:
    assert cobs_encode(bytes.fromhex(raw)).hex() == enc
    assert cobs_decode(bytes.fromhex(enc)).hex() == raw


def test_cobs_long_blocks() -> None:
    x = bytes(range(1, 255))  # 254 non-zero bytes: one full block, no trailing code
    assert cobs_encode(x) == b"\xff" + x
    x = bytes(range(1, 256))
    assert cobs_encode(x) == b"\xff" + bytes(range(1, 255)) + b"\x02\xff"
    x = bytes(range(2, 256)) + b"\x00"
    assert cobs_encode(x) == b"\xff" + bytes(range(2, 256)) + b"\x01\x01"


def test_crc_check_value() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


@pytest.mark.parametrize("bad", ["00", "05", "0311", "031100"])
def test_cobs_rejects(bad: str) -> None:
    with pytest.raises(FrameError) as ei:
        cobs_decode(bytes.fromhex(bad))
    assert ei.value.reason == "cobs"


@given(st.binary(max_size=600))
def test_cobs_round_trip(raw: bytes) -> None:
    enc = cobs_encode(raw)
    assert 0 not in enc
    assert len(enc) <= len(raw) + len(raw) // 254 + 1
    assert cobs_decode(enc) == raw


# -- frames ------------------------------------------------------------------------------------


@given(st.binary(min_size=1, max_size=MAX_PAYLOAD))
def test_frame_round_trip(pkt: bytes) -> None:
    fr = encode_frame(pkt)
    assert fr[-1] == 0 and 0 not in fr[:-1]
    assert len(fr) - 1 <= MAX_FRAME
    assert decode_frame(fr[:-1]) == pkt


def test_frame_length_limits() -> None:
    with pytest.raises(FrameError):
        encode_frame(b"")
    with pytest.raises(FrameError):
        encode_frame(bytes(MAX_PAYLOAD + 1))


def test_every_single_bit_flip_is_caught() -> None:
    pkt = encode_command(42, 2.5, 1.5)
    body = encode_frame(pkt)[:-1]
    d = Deframer()
    for i in range(len(body)):
        for bit in range(8):
            bad = bytearray(body)
            bad[i] ^= 1 << bit
            out = d.feed(bytes(bad) + b"\x00")
            # A flip may create a 0x00 (two pieces) but never passes as a packet.
            assert out == []
    assert d.frames == 0
    assert d.errors >= len(body) * 8


# -- the deframer ------------------------------------------------------------------------------


def test_deframer_split_anywhere() -> None:
    pkts = [encode_command(i, 2.0, 2.0) for i in range(1, 6)]
    stream = b"".join(encode_frame(p) for p in pkts)
    for cut in range(len(stream) + 1):
        d = Deframer()
        got = d.feed(stream[:cut]) + d.feed(stream[cut:])
        assert got == pkts
    d = Deframer()
    got = [p for b in stream for p in d.feed(bytes([b]))]
    assert got == pkts and d.errors == 0


def test_deframer_garbage_cut_and_bad_crc_are_counted_and_resync() -> None:
    good = [encode_measurement(i, i, 100, 5000 * i, 1.5 * i) for i in range(1, 4)]
    frames = [encode_frame(p) for p in good]
    bad_crc = bytearray(frames[1])
    bad_crc[-2] ^= 0x40
    d = Deframer()
    out = []
    out += d.feed(b"\x13\x37\xaa" * 5)  # garbage without a delimiter: joins the next frame
    out += d.feed(b"\x00")  # ... which the delimiter ends: a rejected frame, then resync
    out += d.feed(frames[0])
    out += d.feed(frames[1][:20] + b"\x00")  # a cut frame
    out += d.feed(bytes(bad_crc))  # a bad CRC
    out += d.feed(b"\x00\x00")  # empty frames are ignored
    out += d.feed(frames[2])
    assert out == [good[0], good[2]]
    assert d.frames == 2
    assert d.errors == 3
    assert d.crc_errors >= 1


def test_deframer_overflow_is_bounded() -> None:
    d = Deframer()
    pkt = encode_command(9, 1.0, 3.0)
    out = d.feed(b"\x55" * 10_000)
    assert out == [] and d.pending <= MAX_FRAME
    out = d.feed(b"\x55" * 10 + b"\x00" + encode_frame(pkt))
    assert out == [pkt]
    assert d.overflows == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.integers(0, 2**32 - 1))
def test_deframer_recovers_after_any_garbage(garbage: bytes, seed: int) -> None:
    rng = random.Random(seed)
    pkts = [encode_command(rng.randrange(1, 2**32), 2.0, 2.0) for _ in range(3)]
    d = Deframer()
    out = d.feed(garbage + b"\x00" + b"".join(encode_frame(p) for p in pkts))
    # Garbage can (with odds 2**-16 per piece) pass as a frame; the good ones always come through.
    assert out[-3:] == pkts


# -- golden packets (also read by firmware/test/test_core.c) ---------------------------------


def test_golden_file_is_reproduced_by_the_codec() -> None:
    recs = golden_records()
    kinds = {r[0] for r in recs}
    assert kinds == {"CRC", "C", "M", "BAD"}
    for r in recs:
        if r[0] == "CRC":
            assert crc16_ccitt_false(bytes.fromhex(r[1])) == int(r[2], 16)
        elif r[0] == "C":
            seq, flags, u1, u2 = int(r[1]), int(r[2]), float(r[3]), float(r[4])
            pkt = encode_command(seq, u1, u2, flags)
            assert pkt.hex().upper() == r[5]
            assert encode_frame(pkt).hex().upper() == r[6]
            cmd = decode_command(decode_frame(bytes.fromhex(r[6])[:-1]))
            assert (cmd.seq, cmd.flags, cmd.u1_v, cmd.u2_v) == (seq, flags, u1, u2)
        elif r[0] == "M":
            seq, echo, age, t_us, status = (int(x) for x in r[1:6])
            theta = float(r[6])
            pkt = encode_measurement(seq, echo, age, t_us, theta, status)
            assert pkt.hex().upper() == r[7]
            assert encode_frame(pkt).hex().upper() == r[8]
            m = decode_measurement(decode_frame(bytes.fromhex(r[8])[:-1]))
            assert (m.seq, m.echo_seq, m.echo_age_us, m.t_us, m.status) == (
                seq,
                echo,
                age,
                t_us,
                status,
            )
            assert m.theta_deg == theta or (math.isnan(theta) and math.isnan(m.theta_deg))
        else:
            with pytest.raises(FrameError) as ei:
                decode_frame(bytes.fromhex(r[2]))
            assert ei.value.reason == r[1]
