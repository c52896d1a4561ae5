"""Framing of rig-protocol packets for a byte stream (the serial transport): COBS + CRC-16.

A UDP datagram carries one packet and its boundaries; a serial line carries bytes. Each packet of
:mod:`pam_control.rigproto` is sent on a serial link as one *frame*::

    frame = COBS(packet || CRC16(packet)) || 0x00

* **CRC-16/CCITT-FALSE** (polynomial 0x1021, initial value 0xFFFF, no reflection, no final XOR;
  check value ``0x29B1`` for ``b"123456789"``), appended big-endian like the packets' fields.
* **COBS** (consistent overhead byte stuffing, Cheshire and Baker 1999) removes every 0x00 from
  the packet and its CRC, at a cost of one byte per 254, so 0x00 can delimit frames.
* A receiver that starts mid-frame, or sees garbage, loses at most the bytes up to the next 0x00:
  the next frame decodes (resynchronisation). A frame is rejected (and counted) if its COBS code
  bytes are inconsistent, if it is shorter than a CRC, if its CRC does not match, or if it grows
  past :data:`MAX_FRAME` bytes without a delimiter; empty frames (0x00 0x00) are ignored, so a
  sender may begin with a 0x00 to end whatever partial frame the line holds.

This module is pure: no I/O, no clock. The server's serial plant, ``pam-control rig --serial``,
the firmware under ``firmware/`` (in C) and the golden packets file (``firmware/golden``)
implement the same bytes.
"""

from __future__ import annotations

__all__ = [
    "BAUD_RATES",
    "CRC_SIZE",
    "DEFAULT_BAUD",
    "MAX_FRAME",
    "MAX_PAYLOAD",
    "Deframer",
    "FrameError",
    "cobs_decode",
    "cobs_encode",
    "crc16_ccitt_false",
    "decode_frame",
    "encode_frame",
]

#: Baud rate when none is given (what the reference firmware runs at).
DEFAULT_BAUD = 1_000_000
#: The rates accepted (the POSIX ones and the common USB-serial ones above 115200).
BAUD_RATES = (
    9600,
    19200,
    38400,
    57600,
    115200,
    230400,
    250000,
    460800,
    500000,
    921600,
    1_000_000,
    2_000_000,
)
#: Bytes of CRC after the packet, inside the COBS body.
CRC_SIZE = 2
#: Largest packet a frame may carry (bytes); version-1 packets are 32 and 40.
MAX_PAYLOAD = 64
#: Largest frame without its delimiter: COBS of payload + CRC (one overhead byte per 254).
MAX_FRAME = MAX_PAYLOAD + CRC_SIZE + 1


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_TABLE = _crc_table()


class FrameError(ValueError):
    """A frame is not valid.

    Attributes
    ----------
    reason : str
        ``"cobs"`` (inconsistent code bytes), ``"short"`` (no room for a CRC), ``"crc"``
        (checksum mismatch), ``"length"`` (payload too long to encode, or a frame past
        :data:`MAX_FRAME`).
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data``: poly 0x1021, init 0xFFFF, not reflected, xorout 0.

    Returns
    -------
    int
        The CRC in [0, 0xFFFF]; ``crc16_ccitt_false(b"123456789") == 0x29B1``.
    """
    crc = 0xFFFF
    table = _TABLE
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc


def cobs_encode(data: bytes | bytearray | memoryview) -> bytes:
    """COBS-encode ``data``: the result has no 0x00 and is at most ``len + len // 254 + 1`` long."""
    raw = bytes(data)
    n = len(raw)
    out = bytearray(b"\x00")
    code_at = 0  # where the current block's code byte goes
    code = 1  # the current block's length + 1
    for i, b in enumerate(raw):
        if b == 0:
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
            continue
        out.append(b)
        code += 1
        if code == 0xFF and i + 1 < n:  # a full block (254 bytes) carries no implied zero
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes | bytearray | memoryview) -> bytes:
    """Invert :func:`cobs_encode` (``data`` without the delimiter).

    Raises
    ------
    FrameError
        ``reason="cobs"`` if ``data`` holds a 0x00 or a code byte points past its end.
    """
    raw = bytes(data)
    out = bytearray()
    i = 0
    n = len(raw)
    while i < n:
        code = raw[i]
        if code == 0:
            raise FrameError("cobs", f"COBS code byte 0x00 at offset {i}")
        end = i + code
        if end > n:
            raise FrameError("cobs", f"COBS block at offset {i} runs past the frame ({n} bytes)")
        block = raw[i + 1 : end]
        if 0 in block:
            raise FrameError("cobs", "a 0x00 inside a COBS block")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_frame(packet: bytes | bytearray | memoryview) -> bytes:
    """Frame one packet: ``COBS(packet || CRC16 big-endian) || 0x00``.

    Raises
    ------
    FrameError
        ``reason="length"`` if the packet is empty or longer than :data:`MAX_PAYLOAD` bytes.
    """
    raw = bytes(packet)
    if not 0 < len(raw) <= MAX_PAYLOAD:
        raise FrameError("length", f"a frame carries 1..{MAX_PAYLOAD} bytes (got {len(raw)})")
    crc = crc16_ccitt_false(raw)
    return cobs_encode(raw + bytes((crc >> 8, crc & 0xFF))) + b"\x00"


def decode_frame(body: bytes | bytearray | memoryview) -> bytes:
    """Decode one frame's body (the bytes between two delimiters) to its packet.

    Raises
    ------
    FrameError
        ``"length"``, ``"cobs"``, ``"short"`` or ``"crc"``.
    """
    raw = bytes(body)
    if len(raw) > MAX_FRAME:
        raise FrameError("length", f"frame of {len(raw)} bytes, at most {MAX_FRAME}")
    dec = cobs_decode(raw)
    if len(dec) <= CRC_SIZE:
        raise FrameError("short", f"frame of {len(dec)} decoded bytes has no room for a packet")
    pkt, crc_b = dec[:-CRC_SIZE], dec[-CRC_SIZE:]
    want = crc16_ccitt_false(pkt)
    got = (crc_b[0] << 8) | crc_b[1]
    if got != want:
        raise FrameError("crc", f"frame CRC 0x{got:04X}, computed 0x{want:04X}")
    return pkt


class Deframer:
    """Splits a byte stream into packets; counts what it rejects.

    Feed it whatever a non-blocking read returned; it keeps at most :data:`MAX_FRAME` bytes of
    an unfinished frame between calls (fixed memory whatever the line carries).

    Attributes
    ----------
    frames : int
        Valid frames decoded.
    crc_errors, cobs_errors, short_frames, overflows : int
        Frames rejected by reason; ``overflows`` counts runs of more than :data:`MAX_FRAME`
        bytes without a delimiter (discarded up to the next 0x00).
    discarded_bytes : int
        Bytes thrown away with rejected frames and overflows.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overflow = False
        self.frames = 0
        self.crc_errors = 0
        self.cobs_errors = 0
        self.short_frames = 0
        self.overflows = 0
        self.discarded_bytes = 0

    @property
    def errors(self) -> int:
        """Every rejected frame, whatever the reason."""
        return self.crc_errors + self.cobs_errors + self.short_frames + self.overflows

    @property
    def pending(self) -> int:
        """Bytes of an unfinished frame held (0 while skipping an overflow)."""
        return len(self._buf)

    def reset(self) -> None:
        """Drop the unfinished frame (counters stay)."""
        self._buf.clear()
        self._overflow = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """Take ``data``; return the packets of the frames it completes, in order.

        Never raises for any content of ``data``.
        """
        out: list[bytes] = []
        raw = bytes(data)
        start = 0
        n = len(raw)
        buf = self._buf
        while start < n:
            z = raw.find(0, start)
            chunk_end = n if z < 0 else z
            if not self._overflow:
                buf += raw[start:chunk_end]
                if len(buf) > MAX_FRAME:
                    self.overflows += 1
                    self.discarded_bytes += len(buf)
                    buf.clear()
                    self._overflow = True
            else:
                self.discarded_bytes += chunk_end - start
            if z < 0:
                break
            # A delimiter ends the frame (or the overflow run).
            if self._overflow:
                self._overflow = False
            elif buf:
                try:
                    out.append(decode_frame(buf))
                    self.frames += 1
                except FrameError as exc:
                    self.discarded_bytes += len(buf)
                    if exc.reason == "crc":
                        self.crc_errors += 1
                    elif exc.reason == "short":
                        self.short_frames += 1
                    else:
                        self.cobs_errors += 1
                buf.clear()
            start = z + 1
        return out
